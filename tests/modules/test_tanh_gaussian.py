"""CQL's tanh-Gaussian actor: the head's limits and initialisation, the deterministic rollout policy."""

import torch
from tensordict import TensorDict

from manipagents.modules.tanh_gaussian import CQLPolicy, TanhGaussianHead, make_tanh_gaussian_actor

OBS = ("observation", "state")
SHAPES = {OBS: (2,)}
A = 2


def test_cql_policy_acts_with_tanh_of_the_mean():
    actor = make_tanh_gaussian_actor(SHAPES, A, hidden_dims=(8,))
    td = TensorDict({OBS: torch.randn(5, 2)}, [5])
    action = CQLPolicy(actor)(td.clone())["action"]
    torch.testing.assert_close(action, torch.tanh(actor(td.clone())["loc"]))


def test_tanh_gaussian_head_limits():
    head = TanhGaussianHead(3, 2, hidden_dims=())
    last = head.mlp[0]
    assert last.weight.abs().max() <= 1e-3
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([20.0, -20.0, 10.0, -10.0]))
    loc, scale = head(torch.zeros(1, 3))
    torch.testing.assert_close(loc, torch.tensor([[9.0, -9.0]]))
    torch.testing.assert_close(scale, torch.tensor([[7.5, 0.007]]))
