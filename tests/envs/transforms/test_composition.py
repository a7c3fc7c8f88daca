"""All transforms together: specs, recurrent policies, batched envs, collectors and seeding."""

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import LSTMModule

from manipagents.envs.transforms import ActionDropping, FrameDelay, ObservationNoise, RandomCrop
from tests.envs.transforms.toy_env import EEF, IMAGE, RECEIVED, ToyEnv

STATE_KEYS = ("frame_delay", "observation_noise", "random_crop", "action_dropping", "action_executed")


def robustness_transforms(seed=None):
    """Zhu et al. App. B rates under a 20 Hz controller, plus robomimic's crop (12 -> 8 here)."""
    seeds = [None] * 4 if seed is None else [seed + i for i in range(4)]
    return [
        FrameDelay({IMAGE: 4, EEF: 2}, random_phase=True, seed=seeds[0]),
        ObservationNoise([EEF], 0.01, [IMAGE], 5, seed=seeds[1]),
        RandomCrop([IMAGE], 8, seed=seeds[2]),
        ActionDropping(0.5, seed=seeds[3]),
    ]


def make_env(horizon=6, seed=None):
    return TransformedEnv(
        ToyEnv(horizon=horizon), Compose(InitTracker(), StepCounter(), *robustness_transforms(seed))
    )


def recurrent_policy():
    """Image + proprioception -> LSTM -> tanh action, as the BC-RNN / PPO policies are built."""
    encoder = TensorDictModule(
        lambda image, eef: torch.cat([image.flatten(-3).float() / 255, eef], dim=-1),
        in_keys=[IMAGE, EEF],
        out_keys=["features"],
    )
    lstm = LSTMModule(input_size=8 * 8 * 3 + 3, hidden_size=16, in_key="features", out_key="embedding")
    head = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(16, 7), torch.nn.Tanh()), ["embedding"], ["action"]
    )
    return TensorDictSequential(encoder, lstm, head), lstm.make_tensordict_primer()


def deterministic_policy():
    """Actions that depend on the observations only, so that rollouts differ only through the env."""
    return TensorDictModule(
        lambda eef, step: torch.sin(eef.sum(-1, keepdim=True) + step * torch.arange(1.0, 8.0)),
        in_keys=[EEF, "step_count"],
        out_keys=["action"],
    )


def rollout_values(rollout):
    return rollout.select(IMAGE, EEF, "action", ("next", *IMAGE), ("next", *EEF), ("next", "action_executed"))


def assert_same(a, b):
    assert (a == b).all(), "rollouts differ"


def test_specs_and_recurrent_policy_with_init_tracker_step_counter_and_primer():
    policy, primer = recurrent_policy()
    env = make_env()
    env.append_transform(primer)
    check_env_specs(env)
    rollout = env.rollout(20, policy, break_when_any_done=False)
    assert rollout[IMAGE].shape == (20, 8, 8, 3)
    # the executed action is what the env received; the recurrent state restarts with each episode
    assert torch.equal(rollout["next", "action_executed"], rollout[("next", *RECEIVED)])
    starts = rollout["is_init"][:, 0]
    assert starts.sum() == 4 and torch.equal(starts, rollout["step_count"][:, 0] == 0)
    assert not rollout["recurrent_state_h"][starts].any() and rollout["recurrent_state_h"][~starts].any()


def test_batched_envs_with_transforms_inside_and_outside_pass_check_env_specs():
    inside = SerialEnv(2, [lambda h=h: make_env(h) for h in (4, 6)])
    outside = TransformedEnv(
        SerialEnv(2, [lambda h=h: ToyEnv(horizon=h) for h in (4, 6)]),
        Compose(InitTracker(), StepCounter(), *robustness_transforms()),
    )
    for env in (inside, outside):
        check_env_specs(env)
        rollout = env.rollout(15, break_when_any_done=False)
        assert torch.equal(rollout["next", "action_executed"], rollout[("next", *RECEIVED)])
        assert rollout[("next", *IMAGE)].shape == (2, 15, 8, 8, 3)
        assert not (rollout["step_count"][0] == rollout["step_count"][1]).all()


def test_collector_data_keeps_the_transform_semantics():
    env = SerialEnv(2, [lambda h=h: make_env(h) for h in (4, 6)])
    collector = Collector(env, policy=None, frames_per_batch=40, total_frames=80)
    for batch in collector:
        assert torch.equal(batch["next", "action_executed"], batch[("next", *RECEIVED)])
        dropped = batch["next", "action_dropped"][..., 0]
        assert torch.equal(batch["next", "action_executed"][~dropped], batch["action"][~dropped])
        for key in STATE_KEYS:
            assert key in batch
    collector.shutdown()


def test_seeded_transforms_reproduce_regardless_of_the_global_generator():
    runs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        env = make_env(seed=10)
        env.set_seed(0)
        runs.append(rollout_values(env.rollout(25, deterministic_policy(), break_when_any_done=False)))
    assert_same(runs[0], runs[1])
    other = make_env(seed=20)
    other.set_seed(0)
    assert not (
        rollout_values(other.rollout(25, deterministic_policy(), break_when_any_done=False)) == runs[0]
    ).all()


def test_unseeded_transforms_follow_torch_manual_seed():
    def run(seed):
        torch.manual_seed(seed)
        env = make_env()
        env.set_seed(seed)
        return rollout_values(env.rollout(25, deterministic_policy(), break_when_any_done=False))

    assert_same(run(3), run(3))
    assert not (run(3) == run(4)).all()


def test_parallel_env_is_seeded_by_env_set_seed():
    """ParallelEnv.set_seed seeds every worker, so transforms inside the workers reproduce."""

    def run(global_seed):
        torch.manual_seed(global_seed)
        env = ParallelEnv(2, make_env, mp_start_method="fork")
        env.set_seed(7)
        rollout = rollout_values(env.rollout(12, deterministic_policy(), break_when_any_done=False))
        check_env_specs(env)
        env.close()
        return rollout

    first, second = run(0), run(1)
    assert_same(first, second)
    assert not torch.equal(first[("next", *IMAGE)][0], first[("next", *IMAGE)][1])
