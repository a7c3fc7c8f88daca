"""Critics, the critic ensemble, BCQ's perturbation actor and argmax-Q rollout policy."""

import copy

import pytest
import torch
from tensordict import TensorDict

from manipagents.modules import make_actor
from manipagents.modules.critics import (
    ArgmaxQPolicy,
    PerturbationActor,
    PolicySampler,
    QEnsemble,
    QNetwork,
    cat_broadcast,
    evaluation_mode,
    make_qvalue_ensemble,
    set_training,
)

OBS = ("observation", "state")
SHAPES = {OBS: (3,)}


def linear_critic(weight, bias=0.0):
    """``Q(s, a) = weight . [s, a] + bias`` (no hidden layer)."""
    critic = QNetwork(SHAPES, action_dim=len(weight) - 3, hidden_dims=())
    with torch.no_grad():
        critic.mlp[0].weight.copy_(torch.tensor([weight]))
        critic.mlp[0].bias.fill_(bias)
    return critic


def obs_td(states):
    states = torch.as_tensor(states, dtype=torch.float32)
    return TensorDict({OBS: states}, batch_size=states.shape[:-1])


class FixedSampler(torch.nn.Module):
    """Proposes the same candidates ``[*B, n, A]`` for every call."""

    in_keys = (OBS,)

    def __init__(self, candidates):
        super().__init__()
        self.candidates = candidates

    def sample(self, condition, n):
        assert n == self.candidates.shape[-2]
        return self.candidates


def test_qnetwork_known_value_and_broadcast_over_samples():
    critic = linear_critic([1.0, -2.0, 0.5, 3.0, -1.0], bias=0.25)
    s = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 1.0]])
    a = torch.tensor([[[0.5, 0.5], [-1.0, 1.0]], [[0.0, 0.0], [1.0, -1.0]]])  # [B=2, K=2, A=2]
    expected = torch.empty(2, 2, 1)
    for b in range(2):
        for k in range(2):
            expected[b, k, 0] = 1 * s[b, 0] - 2 * s[b, 1] + 0.5 * s[b, 2] + 3 * a[b, k, 0] - a[b, k, 1] + 0.25
    torch.testing.assert_close(critic(obs_td(s), a), expected)
    torch.testing.assert_close(critic(obs_td(s), a[:, 1]), expected[:, 1])


def test_cat_broadcast_rejects_mismatched_batch():
    with pytest.raises(ValueError, match="cannot broadcast"):
        cat_broadcast(torch.zeros(4, 3), torch.zeros(5, 2, 2))


def test_qensemble_matches_members_and_routes_gradients():
    critics = [QNetwork(SHAPES, 2, hidden_dims=(8,)) for _ in range(3)]
    ensemble = QEnsemble(critics)
    obs, a = obs_td(torch.randn(5, 3)), torch.randn(5, 4, 2)
    values = ensemble(obs, a)
    assert values.shape == (3, 5, 4, 1)
    for j, critic in enumerate(critics):
        torch.testing.assert_close(values[j], critic(obs, a))
        torch.testing.assert_close(ensemble(obs, a, member=j), critic(obs, a))
    assert not torch.allclose(values[0], values[1]), "members must keep their own initialisation"
    ensemble(obs, a, member=1).sum().backward()
    grads = ensemble.params["mlp", "0", "weight"].grad
    assert grads[1].abs().sum() > 0
    assert grads[0].abs().sum() == 0 and grads[2].abs().sum() == 0


def test_qensemble_parameters_can_be_swapped():
    ensemble = make_qvalue_ensemble(SHAPES, 2, num_critics=2, hidden_dims=(8,))
    obs, a = obs_td(torch.randn(5, 3)), torch.randn(5, 2)
    zeros = TensorDict.from_module(ensemble).data.clone().zero_()
    with zeros.to_module(ensemble):
        assert ensemble(obs, a).abs().sum() == 0
    assert ensemble(obs, a).abs().sum() > 0


def test_qensemble_evaluates_given_parameters_without_swapping():
    critics = [QNetwork(SHAPES, 2, hidden_dims=(8,)) for _ in range(2)]
    others = [QNetwork(SHAPES, 2, hidden_dims=(8,)) for _ in range(2)]
    ensemble = QEnsemble(critics)
    other_params = TensorDict.from_module(QEnsemble(others))
    obs, a = obs_td(torch.randn(5, 3)), torch.randn(5, 4, 2)
    values = ensemble(obs, a, params=other_params)
    for j, critic in enumerate(others):
        torch.testing.assert_close(values[j], critic(obs, a))
    torch.testing.assert_close(ensemble(obs, a, member=1, params=other_params), others[1](obs, a))
    torch.testing.assert_close(ensemble(obs, a)[0], critics[0](obs, a))  # its own values are untouched
    # detached parameters: the value still reaches the action, never the ensemble's parameters
    action = a.clone().requires_grad_()
    ensemble(obs, action, member=0, params=TensorDict.from_module(ensemble).detach()).sum().backward()
    assert action.grad.abs().sum() > 0
    assert all(p.grad is None for p in ensemble.parameters())


def test_qensemble_detached_evaluation_equals_detached_parameters():
    ensemble = make_qvalue_ensemble(SHAPES, 2, num_critics=2, hidden_dims=(8,))
    params = TensorDict.from_module(ensemble)
    obs, a = obs_td(torch.randn(5, 3)), torch.randn(5, 2)
    for member in (None, 1):
        action = a.clone().requires_grad_()
        value = ensemble(obs, action, member=member, params=params, detached=True)
        torch.testing.assert_close(value, ensemble(obs, a, member=member, params=params.detach()))
        value.sum().backward()
        assert action.grad.abs().sum() > 0
        assert all(p.grad is None for p in ensemble.parameters())


class _Flagged(torch.nn.Module):
    """A module whose own ``train()`` also sets a module outside its tree."""

    def __init__(self, outside):
        super().__init__()
        self.inner = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Dropout())
        self.__dict__["outside"] = outside

    def train(self, mode=True):
        self.outside.train(mode)
        return super().train(mode)


@pytest.mark.parametrize("overrides_train", [False, True])
def test_set_training_sets_every_flag_that_train_sets(overrides_train):
    outside = torch.nn.Dropout()
    tree = torch.nn.Sequential(
        torch.nn.Linear(2, 2), _Flagged(outside) if overrides_train else torch.nn.Sequential(torch.nn.Dropout())
    )
    reference = copy.deepcopy(tree)
    for mode in (False, True, False):
        set_training(tree, mode)
        reference.train(mode)
        assert [m.training for m in tree.modules()] == [m.training for m in reference.modules()] == [mode] * len(
            list(tree.modules())
        )
        if overrides_train:
            assert outside.training is mode


def test_evaluation_mode_restores_each_module_and_reaches_the_ensemble_computation():
    ensemble = make_qvalue_ensemble(SHAPES, 2, num_critics=2, hidden_dims=(8,))
    other = torch.nn.Dropout().eval()
    with evaluation_mode(ensemble, other, None):
        assert not any(m.training for m in ensemble.modules())
        assert not any(m.training for m in ensemble._base.modules())
    assert all(m.training for m in ensemble.modules()) and all(m.training for m in ensemble._base.modules())
    assert not other.training


def test_perturbation_actor_known_value_and_clamp():
    actor = PerturbationActor(SHAPES, 2, hidden_dims=(), scale=0.05)
    with torch.no_grad():
        actor.mlp[0].weight.zero_()
        actor.mlp[0].bias.copy_(torch.tensor([1.0, -2.0]))
    a = torch.tensor([[0.2, 0.3], [0.99, -0.99]])
    expected = torch.stack(
        [a[:, 0] + 0.05 * torch.tanh(torch.tensor(1.0)), a[:, 1] + 0.05 * torch.tanh(torch.tensor(-2.0))], -1
    )
    expected = expected.clamp(-1, 1)
    out = actor(obs_td(torch.randn(2, 3)), a)
    torch.testing.assert_close(out, expected)
    assert out[1, 0] == 1.0 and out[1, 1] == -1.0


def test_argmax_policy_picks_best_candidate_of_critic_one():
    # critic 1 prefers large a[0]; critic 2 prefers small a[0]: the policy must follow critic 1
    ensemble = QEnsemble([linear_critic([0, 0, 0, 1.0, 0]), linear_critic([0, 0, 0, -1.0, 0])])
    candidates = torch.tensor([[[0.1, 0.0], [0.7, 0.5], [-0.3, 0.2]], [[-0.9, 0.1], [-0.2, -0.4], [-0.5, 0.3]]])
    policy = ArgmaxQPolicy(FixedSampler(candidates), ensemble, num_samples=3)
    out = policy(obs_td(torch.randn(2, 3)))
    torch.testing.assert_close(out["action"], torch.tensor([[0.7, 0.5], [-0.2, -0.4]]))
    assert policy.out_keys == ["action"] and OBS in policy.in_keys


def test_argmax_policy_perturbs_candidates_before_scoring():
    ensemble = QEnsemble([linear_critic([0, 0, 0, 0, 1.0])] * 2)
    actor = PerturbationActor(SHAPES, 2, hidden_dims=(), scale=0.05)
    with torch.no_grad():
        actor.mlp[0].weight.zero_()
        actor.mlp[0].bias.copy_(torch.tensor([0.0, 10.0]))  # +0.05 on a[1]
    candidates = torch.tensor([[[0.5, 0.2], [0.1, 0.1]]])
    policy = ArgmaxQPolicy(FixedSampler(candidates), ensemble, actor, num_samples=2)
    out = policy(obs_td(torch.zeros(1, 3)))
    torch.testing.assert_close(out["action"], torch.tensor([[0.5, 0.25]]))


def test_argmax_policy_with_unbatched_state():
    ensemble = QEnsemble([linear_critic([0, 0, 0, 1.0, 0])] * 2)
    policy = ArgmaxQPolicy(FixedSampler(torch.tensor([[0.1, 0.0], [0.6, 0.2]])), ensemble, num_samples=2)
    torch.testing.assert_close(policy(obs_td(torch.zeros(3)))["action"], torch.tensor([0.6, 0.2]))


def test_policy_sampler_draws_from_the_actor_distribution():
    actor = make_actor(SHAPES, 2, head="gaussian", mlp_dims=(8,))
    sampler = PolicySampler(actor)
    obs = obs_td(torch.randn(3, 3))
    samples = sampler.sample(obs, 4000)
    assert samples.shape == (3, 4000, 2)
    dist = sampler.distribution(obs)
    torch.testing.assert_close(samples.mean(1), dist.mean, atol=0.05, rtol=0)
    torch.testing.assert_close(sampler.log_prob(obs, samples[:, 0]), dist.log_prob(samples[:, 0]))
