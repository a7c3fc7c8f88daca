"""ActionDropping: executed actions, binomial drop rates, first step, per-sub-env resets."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from manipagents.envs.transforms import ActionDropping
from tests.envs.transforms.toy_env import RECEIVED, ToyEnv


def counting_policy(batch=()):
    """A policy whose every action is new: its entries are the (global) call count / 1e4."""
    calls = {"n": 0}

    def act(step_count):
        calls["n"] += 1
        return torch.full((*batch, 7), calls["n"] / 1e4)

    return TensorDictModule(act, in_keys=["step_count"], out_keys=["action"])


def make_env(p, horizon=10_000, seed=0):
    return TransformedEnv(ToyEnv(horizon=horizon), Compose(StepCounter(), ActionDropping(p, seed=seed)))


def check_semantics(rollout):
    """Along the time dimension (last batch dim): Zhu et al. App. B.A, step by step."""
    action, executed = rollout["action"], rollout["next", "action_executed"]
    dropped, first = rollout["next", "action_dropped"][..., 0], rollout["step_count"][..., 0] == 0
    # what the env executed is what is recorded
    assert torch.equal(rollout[("next", *RECEIVED)], executed)
    # kept: the policy's action; dropped: the previous executed action; never dropped first
    assert torch.equal(executed[~dropped], action[~dropped])
    assert not dropped[first].any()
    previous = torch.cat([torch.zeros_like(executed[..., :1, :]), executed[..., :-1, :]], dim=-2)
    assert torch.equal(executed[dropped], previous[dropped])
    # the root entry is the last executed action, i.e. the transform's state
    assert torch.equal(
        rollout["action_executed"][..., 1:, :][~first[..., 1:]], previous[..., 1:, :][~first[..., 1:]]
    )


@pytest.mark.parametrize("p", [0.5, 0.2])
def test_drop_rate_is_binomial_and_drops_are_independent(p):
    n = 3000
    rollout = make_env(p).rollout(n, counting_policy())
    check_semantics(rollout)
    dropped = rollout["next", "action_dropped"][1:, 0].double()  # step 0 is never dropped
    trials = len(dropped)
    assert abs(dropped.sum().item() - p * trials) < 4 * (trials * p * (1 - p)) ** 0.5
    # P(drop | previous drop) is p as well: drops are independent draws, not a hold
    after_drop = dropped[1:][dropped[:-1] == 1]
    k = len(after_drop)
    assert abs(after_drop.sum().item() - p * k) < 4 * (k * p * (1 - p)) ** 0.5


def test_extreme_probabilities():
    never = make_env(0.0).rollout(50, counting_policy())
    assert not never["next", "action_dropped"].any()
    assert torch.equal(never["next", "action_executed"], never["action"])
    always = make_env(1.0).rollout(50, counting_policy())
    # the first policy action is executed, then repeated forever
    assert torch.equal(always["next", "action_executed"], always["action"][:1].expand(50, 7))
    with pytest.raises(ValueError, match="p must be"):
        ActionDropping(1.5)


def test_first_step_after_each_reset_executes_the_policy_action_per_sub_env():
    env = TransformedEnv(
        SerialEnv(2, [lambda: ToyEnv(horizon=3), lambda: ToyEnv(horizon=5)]),
        Compose(StepCounter(), ActionDropping(1.0)),
    )
    rollout = env.rollout(30, counting_policy((2,)), break_when_any_done=False)
    check_semantics(rollout)
    executed, action = rollout["next", "action_executed"], rollout["action"]
    for env_index, horizon in enumerate((3, 5)):
        # with p = 1 each episode repeats its first action
        for start in range(0, 30 - horizon + 1, horizon):
            episode = executed[env_index, start : start + horizon]
            assert torch.equal(episode, action[env_index, start].expand_as(episode))
    check_env_specs(env)


def test_sub_envs_drop_independently_inside_a_batched_env():
    env = SerialEnv(2, lambda: make_env(0.5, seed=None))
    env.set_seed(0)
    torch.manual_seed(0)
    rollout = env.rollout(200, counting_policy((2,)))
    check_semantics(rollout)
    dropped = rollout["next", "action_dropped"][..., 0]
    assert not torch.equal(dropped[0], dropped[1])
    check_env_specs(env)
