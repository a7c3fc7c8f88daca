"""Loss maths shared by the losses: Bellman targets and the entries a transition loss reads."""

import pytest
import torch

from manipagents.losses._utils import TransitionKeys, bellman_target, transition_in_keys


def test_bellman_target_known_values():
    reward = torch.tensor([[1.0], [2.0], [0.5]])
    terminated = torch.tensor([[False], [True], [False]])
    next_value = torch.tensor([[10.0], [10.0], [-4.0]])
    torch.testing.assert_close(
        bellman_target(reward, terminated, next_value, 0.9), torch.tensor([[10.0], [2.0], [-3.1]])
    )
    discount = torch.tensor([[0.5], [0.5], [0.25]])
    torch.testing.assert_close(
        bellman_target(reward, terminated, next_value, discount, infinite_horizon=True),
        torch.tensor([[6.0], [4.0], [-0.5]]),
    )
    with pytest.raises(ValueError, match="same shape"):
        bellman_target(reward.squeeze(-1), terminated, next_value, 0.9)
    with pytest.raises(ValueError, match="discount"):
        bellman_target(reward, terminated, next_value, discount.squeeze(-1))


def test_transition_in_keys_lists_both_ends_of_the_transition_once():
    keys = transition_in_keys(TransitionKeys(terminated="done"), [("observation", "a"), ("observation", "a"), "b"])
    assert keys == [
        ("observation", "a"), "b", "action", ("next", "observation", "a"), ("next", "b"), ("next", "reward"), ("next", "done"),
    ]
