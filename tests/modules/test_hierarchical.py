"""Subgoal planner, state value, value-guided planner and the hierarchical rollout policy."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs import GymEnv, InitTracker, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules import set_recurrent_mode

from manipagents.modules import make_actor
from manipagents.modules.hierarchical import BCQStateValue, HierarchicalPolicy, SubgoalPlanner, ValueGuidedPlanner

A, B, C = ("observation", "a"), ("observation", "b"), ("observation", "c")


def _linear(layer: nn.Module) -> nn.Linear:
    linears = [m for m in layer.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == 1, "hidden_dims=() gives one linear layer"
    return linears[0]


def _hand_set_planner() -> SubgoalPlanner:
    """Subgoal entries a (2) and b (1), condition c (1), latent 1, GMM prior with 2 modes.

    encoder: mean 0.5, logvar log(0.25); prior: means (-1, 1), logvars (0, log 4),
    weights (1/4, 3/4); decoder: x_hat = (z, 2 z, c) in sorted key order (a0, a1, b).
    """
    planner = SubgoalPlanner({B: (1,), A: (2,)}, {C: (1,)}, latent_dim=1, hidden_dims=(), num_modes=2)
    with torch.no_grad():
        encoder = _linear(planner.vae.encoder_mlp)
        encoder.weight.zero_()
        encoder.bias.copy_(torch.tensor([0.5, math.log(0.25)]))
        prior = _linear(planner.vae.prior_mlp)
        prior.weight.zero_()
        prior.bias.copy_(torch.tensor([-1.0, 1.0, 0.0, math.log(4.0), 0.0, math.log(3.0)]))
        decoder = _linear(planner.vae.decoder_mlp)  # input [z, c]
        decoder.weight.copy_(torch.tensor([[1.0, 0.0], [2.0, 0.0], [0.0, 1.0]]))
        decoder.bias.zero_()
    return planner


def _normal_log_pdf(x: float, mean: float, var: float) -> float:
    return -0.5 * (math.log(2 * math.pi * var) + (x - mean) ** 2 / var)


def test_planner_loss_terms_known_values_with_gmm_prior():
    planner = _hand_set_planner()
    subgoal = TensorDict({A: torch.tensor([[0.3, -0.2], [1.0, 2.0]]), B: torch.tensor([[0.7], [-1.0]])}, [2])
    condition = TensorDict({C: torch.tensor([[0.1], [0.5]])}, [2])
    torch.manual_seed(3)
    eps = torch.randn(2, 1)
    torch.manual_seed(3)
    terms = planner.loss_terms(subgoal, condition).detach()
    for i in range(2):
        z = 0.5 + 0.5 * float(eps[i])
        (a0, a1), b, c = subgoal[A][i].tolist(), float(subgoal[B][i]), float(condition[C][i])
        # per-entry MSE averaged across entries (robomimic), not a flat mean over the 3 values
        reconstruction = 0.5 * (((z - a0) ** 2 + (2 * z - a1) ** 2) / 2 + (c - b) ** 2)
        log_q = _normal_log_pdf(z, 0.5, 0.25)
        log_p = math.log(0.25 * math.exp(_normal_log_pdf(z, -1.0, 1.0)) + 0.75 * math.exp(_normal_log_pdf(z, 1.0, 4.0)))
        assert float(terms["reconstruction_loss"][i]) == pytest.approx(reconstruction, rel=1e-5)
        assert float(terms["kl_loss"][i]) == pytest.approx(log_q - log_p, rel=1e-5, abs=1e-6)
    torch.testing.assert_close(terms["encoder_variance"], torch.full((2,), 0.25))


def test_planner_flat_subgoals_round_trip_in_sorted_key_order():
    planner = SubgoalPlanner({B: (1,), A: (2,)}, {C: (1,)}, latent_dim=2, hidden_dims=(8,), num_modes=2)
    assert planner.subgoal_keys == [A, B] and planner.subgoal_dim == 3
    flat = torch.arange(12.0).reshape(4, 3)
    parts = planner.unflatten(flat)
    assert parts[A].tolist() == flat[:, :2].tolist() and parts[B].tolist() == flat[:, 2:].tolist()
    torch.testing.assert_close(planner.flatten(parts), flat)
    condition = TensorDict({C: torch.randn(4, 5, 1)}, [4, 5])
    assert planner.sample(condition, 7).shape == (4, 5, 7, 3)
    assert planner.propose(condition).shape == (4, 5, 3)
    with pytest.raises(ValueError, match="low-dimensional"):
        SubgoalPlanner({("observation", "images", "agentview"): (8, 8, 3)}, {C: (1,)})
    with pytest.raises(KeyError, match="subgoal entry"):
        planner.flatten(TensorDict({A: torch.zeros(4, 2)}, [4]))


class _FixedSampler(nn.Module):
    """Proposes the same candidate actions for every state."""

    in_keys = (A,)

    def __init__(self, candidates: torch.Tensor) -> None:
        super().__init__()
        self.candidates = candidates

    def sample(self, condition, n):
        assert n == self.candidates.shape[0]
        return self.candidates.expand(*condition.batch_size, *self.candidates.shape)


class _QuadraticCritic(nn.Module):
    """Q_0(s, a) = -(a - s_0)^2 (member 0); other members are never used for the value."""

    in_keys = (A,)

    def forward(self, observation, action, member=None):
        assert member == 0, "the state value uses critic 0 only"
        target = observation[A][..., :1].unsqueeze(-2)
        return -(action - target).square().sum(-1, keepdim=True)


def test_state_value_is_the_best_sampled_action_value():
    candidates = torch.tensor([[-1.0], [0.0], [0.4], [2.0]])
    value = BCQStateValue(_FixedSampler(candidates), _QuadraticCritic(), num_action_samples=4)
    obs = TensorDict({A: torch.tensor([[0.5, 0.0], [1.5, 0.0], [-3.0, 0.0]])}, [3])
    # best candidates 0.4, 2.0 and -1.0
    torch.testing.assert_close(value(obs), torch.tensor([[-0.01], [-0.25], [-4.0]]))

    class Shift(nn.Module):  # a "perturbation" adding 0.1 to every candidate
        in_keys = (A,)

        def forward(self, observation, action):
            return action + 0.1

    perturbed = BCQStateValue(_FixedSampler(candidates), _QuadraticCritic(), Shift(), num_action_samples=4)
    torch.testing.assert_close(perturbed(obs), torch.tensor([[0.0], [-0.36], [-4.41]]))


class _LinearValue(nn.Module):
    """V(s) = w . a (hand-built)."""

    in_keys = (A,)

    def __init__(self, weight) -> None:
        super().__init__()
        self.weight = torch.tensor(weight)

    def forward(self, observation):
        return (observation[A] * self.weight).sum(-1, keepdim=True)


def test_value_guided_planner_keeps_the_argmax_over_subgoal_values():
    planner = SubgoalPlanner({A: (2,), B: (1,)}, {C: (1,)}, latent_dim=2, hidden_dims=(16,), num_modes=3)
    condition = TensorDict({C: torch.randn(6, 1)}, [6])
    for weight in ([1.0, 0.0], [0.0, -1.0]):
        high_level = ValueGuidedPlanner(planner, _LinearValue(weight), num_subgoals=20)
        torch.manual_seed(1)
        chosen = high_level.propose(condition)
        torch.manual_seed(1)
        candidates = planner.sample(condition, 20)  # the same draws
        scores = (candidates[..., :2] * torch.tensor(weight)).sum(-1)
        expected = candidates[torch.arange(6), scores.argmax(-1)]
        torch.testing.assert_close(chosen, expected)
        assert not torch.allclose(chosen, candidates[:, 0])  # not just the first sample
    with pytest.raises(ValueError, match="not subgoal entries"):

        class ReadsC(_LinearValue):
            in_keys = (C,)

        ValueGuidedPlanner(planner, ReadsC([1.0]))


class _ObservationPlanner(nn.Module):
    """Proposes ``10 * obs + call number`` and records which batch rows it planned for."""

    in_keys = (A,)
    subgoal_dim = 3

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[int] = []

    def propose(self, condition):
        self.calls.append(condition.batch_size[0])
        return 10 * condition[A] + len(self.calls)

    def unflatten(self, subgoal):
        return TensorDict({A: subgoal}, batch_size=subgoal.shape[:-1])


def _goal_actor():
    return make_actor(
        {A: (3,)}, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1}, goal_shapes={A: (3,)}
    )


def test_policy_refreshes_subgoal_and_actor_state_every_h_steps_per_env():
    actor, planner, horizon, steps = _goal_actor(), _ObservationPlanner(), 4, 11
    policy = HierarchicalPolicy(actor, planner, subgoal_horizon=horizon)
    obs = torch.randn(2, steps, 3)
    episode_start = torch.zeros(2, steps, 1, dtype=torch.bool)
    episode_start[:, 0] = True
    episode_start[1, 2] = True  # env 1 starts a new episode at step 2
    td = TensorDict({"subgoal_step": torch.zeros(2, 1, dtype=torch.long), "subgoal": torch.zeros(2, 3)}, [2])
    actions, subgoals = [], []
    for t in range(steps):
        td.update({A: obs[:, t], "is_init": episode_start[:, t]})
        out = policy(td)
        assert torch.equal(out["is_init"], episode_start[:, t])
        actions.append(out["action"])
        subgoals.append(out["next", "subgoal"])
        td = step_mdp(out, keep_other=True, exclude_action=False)
    refresh_steps = {0: [0, 4, 8], 1: [0, 2, 6, 10]}
    refresh = torch.zeros(2, steps, 1, dtype=torch.bool)
    goal = torch.zeros(2, steps, 3)
    for env, starts in refresh_steps.items():
        refresh[env, starts] = True
        for start, end in pairwise([*starts, steps]):
            goal[env, start:end] = 10 * obs[env, start]
    # only the environments due for a subgoal were planned for: calls at steps 0, 2, 4, 6, 8, 10
    assert planner.calls == [2, 1, 1, 1, 1, 1]
    offsets = torch.stack(subgoals, 1) - goal  # the call number, constant within a block
    for env, starts in refresh_steps.items():
        for start, end in pairwise([*starts, steps]):
            block = offsets[env, start:end]
            torch.testing.assert_close(block, torch.full_like(block, float(offsets[env, start, 0].round())))
    goal = torch.stack(subgoals, 1)
    with set_recurrent_mode(True):
        expected = actor(TensorDict({A: obs, ("goal", *A): goal, "is_init": refresh}, [2, steps]))["action"]
    torch.testing.assert_close(torch.stack(actions, 1), expected, atol=1e-5, rtol=0)
    with set_recurrent_mode(True):
        no_reset = actor(TensorDict({A: obs, ("goal", *A): goal, "is_init": episode_start}, [2, steps]))["action"]
    assert not torch.allclose(no_reset[0, 4:], expected[0, 4:], atol=1e-4)


def test_policy_needs_its_state_entries_and_a_goal_conditioned_actor():
    planner = _ObservationPlanner()
    policy = HierarchicalPolicy(_goal_actor(), planner)
    td = TensorDict({A: torch.zeros(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        policy(td)
    plain = make_actor({A: (3,)}, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1})
    with pytest.raises(ValueError, match="goal_shapes"):
        HierarchicalPolicy(plain, planner)


def test_policy_state_is_carried_by_the_environment():
    key = "observation"
    actor = make_actor(
        {key: (3,)}, 1, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8, "num_layers": 1}, goal_shapes={key: (3,)}
    )
    planner = SubgoalPlanner({key: (3,)}, {key: (3,)}, latent_dim=2, hidden_dims=(8,), num_modes=2)
    policy = HierarchicalPolicy(actor, planner, subgoal_horizon=4)
    env = TransformedEnv(GymEnv("Pendulum-v1"), InitTracker())
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    rollout = env.rollout(10, policy)
    assert rollout["subgoal_step"].squeeze(-1).tolist() == list(range(10))
    subgoal = rollout["next", "subgoal"]
    changed = (subgoal[1:] != subgoal[:-1]).any(-1)
    assert changed.tolist() == [(t % 4 == 0) for t in range(1, 10)]
