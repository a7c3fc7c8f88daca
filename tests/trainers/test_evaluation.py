"""Evaluation rollouts counted on scripted environments; the rollout policy wrapper."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv, StepCounter, TransformedEnv

from manipagents.data.normalize import Normalizer
from manipagents.trainers.evaluation import RolloutPolicy, evaluate, record_video


class ScriptedTask(EnvBase):
    """Succeeds at step ``success_step`` if the action exceeds ``threshold`` (reward 1 then)."""

    def __init__(self, threshold: float, success_step: int):
        super().__init__(batch_size=torch.Size([]))
        self.threshold, self.success_step = threshold, success_step
        self.observation_spec = Composite(
            observation=Composite(x=Unbounded(shape=(1,))),
            success=Categorical(2, shape=(1,), dtype=torch.bool),
            frame=Bounded(0, 255, shape=(4, 4, 3), dtype=torch.uint8),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _obs(self):
        frame = torch.full((4, 4, 3), self.t, dtype=torch.uint8)
        return {"observation": {"x": torch.tensor([self.threshold])}, "frame": frame}

    def _reset(self, tensordict=None, **kwargs):
        self.t = 0
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict({**self._obs(), "success": false, "done": false, "terminated": false.clone()}, [])

    def _step(self, tensordict):
        self.t += 1
        success = bool(tensordict["action"].item() > self.threshold and self.t >= self.success_step)
        flag = torch.tensor([success])
        return TensorDict(
            {**self._obs(), "success": flag, "reward": flag.float(), "done": flag.clone(), "terminated": flag.clone()}, []
        )

    def _set_seed(self, seed):
        pass


def scripted_env(horizon: int = 6):
    tasks = [(0.0, 2), (0.3, 4), (0.6, 1)]  # with action 0.5: success at step 2, at step 4, never
    base = SerialEnv(3, [lambda t=t: ScriptedTask(*t) for t in tasks])
    return TransformedEnv(base, StepCounter(max_steps=horizon))


def constant_policy(value: float = 0.5):
    return TensorDictModule(lambda x: torch.full_like(x, value), in_keys=[("observation", "x")], out_keys=["action"])


def test_success_rate_return_and_length_over_rounds():
    env = scripted_env()
    result = evaluate(env, constant_policy(), 5, max_steps=6)
    # round 1: envs 0, 1, 2 -> success (2 steps), success (4 steps), failure (6 steps);
    # round 2: envs 0, 1 only. Env 0 succeeds again after its automatic reset in each
    # round; those later episodes must not count.
    assert result.num_rollouts == 5
    assert result.success_rate == pytest.approx(4 / 5)
    assert result.mean_return == pytest.approx(4 / 5)
    assert result.mean_length == pytest.approx((2 + 4 + 6 + 2 + 4) / 5)
    env.close()


def test_no_success_with_a_bad_policy_and_missing_success_flag():
    env = scripted_env()
    result = evaluate(env, constant_policy(-1.0), 3, max_steps=6)
    assert (result.success_rate, result.mean_return, result.mean_length) == (0.0, 0.0, 6.0)
    with pytest.raises(KeyError, match="success"):
        evaluate(env, constant_policy(), 1, max_steps=6, success_key=("next", "solved"))
    env.close()


def test_record_video_collects_one_episode_of_frames():
    env = scripted_env()
    frames = record_video(env, constant_policy(), max_steps=6, frame_key="frame")
    assert frames.dtype == np.uint8 and frames.shape == (3, 4, 4, 3)  # reset + 2 steps to success
    assert [int(f[0, 0, 0]) for f in frames] == [0, 1, 2]
    env.close()


def test_rollout_policy_normalises_inputs_and_maps_actions_back():
    stats = {
        "observation.x": {"mean": np.array([2.0]), "std": np.array([4.0]), "min": np.array([0.0]), "max": np.array([1.0])},
        "action": {"mean": np.array([0.0]), "std": np.array([1.0]), "min": np.array([10.0]), "max": np.array([30.0])},
    }
    normalizer = Normalizer(stats, {"observation.x": "mean_std", "action": "min_max"})
    identity = TensorDictModule(nn.Identity(), in_keys=[("observation", "x")], out_keys=["action"])
    policy = RolloutPolicy(identity, normalizer=normalizer)
    td = TensorDict({"observation": {"x": torch.tensor([[6.0], [-2.0]])}}, [2])
    out = policy(td)
    # x -> (x - 2) / 4 = [1, -1] -> action in [-1, 1] -> mapped to [10, 30]
    assert out["action"].flatten().tolist() == [30.0, 10.0]
    assert out["observation", "x"].flatten().tolist() == [6.0, -2.0], "the env's observations are not modified"


def test_deterministic_rollouts_take_the_most_likely_mode():
    from manipagents.modules import make_actor

    torch.manual_seed(0)
    actor = make_actor({("observation", "x"): (1,)}, 2, mlp_dims=(8,), num_modes=5).eval()
    td = TensorDict({"observation": {"x": torch.randn(64, 1)}}, [64])
    with torch.no_grad():
        dist = actor.get_dist(td.clone())
        best = dist.deterministic_sample
        deterministic = RolloutPolicy(actor, deterministic=True)(td.clone())["action"]
        sampled = RolloutPolicy(actor)(td.clone())["action"]
    assert torch.allclose(deterministic, best)
    # low-noise sampling picks a mode at random: some states get another mode's mean
    assert not torch.allclose(sampled, best, atol=1e-3)
    modes = dist.loc  # [64, 5, 2]
    distance = (sampled.unsqueeze(-2) - modes).abs().amax(-1).min(-1).values
    assert distance.max() < 1e-2, "every sampled action is (almost exactly) one mode's mean"
