"""HBCLoss: planner and actor terms, subgoal targets, goal conditioning, gradient isolation, learning."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from manipagents.data.replay import make_replay_buffer
from manipagents.losses import BCRNNLoss
from manipagents.losses.hbc import HBCLoss
from manipagents.modules import make_actor
from manipagents.modules.hierarchical import SubgoalPlanner
from tests.trainers.synthetic import OBS_SHAPES, SyntheticSource

POS = ("observation", "pos")
SHAPES = {POS: (2,)}


def _loss(mode: str = "separate", hidden: int = 16, **kwargs) -> HBCLoss:
    planner = SubgoalPlanner(SHAPES, SHAPES, latent_dim=2, hidden_dims=(hidden,), num_modes=3)
    actor = make_actor(SHAPES, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": hidden}, goal_shapes=SHAPES)
    return HBCLoss(planner, BCRNNLoss(actor), mode=mode, **kwargs)


def _batch(b: int = 8, t: int = 5) -> TensorDict:
    goal = torch.randn(b, 1, 2).expand(b, t, 2)
    return TensorDict(
        {
            POS: torch.randn(b, t, 2),
            ("goal", *POS): goal,
            "action": torch.rand(b, t, 2) * 2 - 1,
            "mask": torch.ones(b, t, dtype=torch.bool),
        },
        [b, t],
    )


def test_output_terms_and_errors():
    loss = _loss()
    out = loss(_batch())
    assert {"loss_planner", "loss_actor", "planner_reconstruction_loss", "planner_kl_loss", "l2"} <= set(out.keys())
    assert all(v.ndim == 0 for v in out.values())
    assert not out["planner_kl_loss"].requires_grad and out["loss_planner"].requires_grad
    assert set(loss.in_keys) >= {POS, ("goal", *POS), "action", "mask"}
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        loss(_batch()[:, 0])
    with pytest.raises(KeyError, match="subgoal entry"):
        loss(_batch().exclude("goal"))
    with pytest.raises(ValueError, match="unknown mode"):
        _loss(mode="joint")


def test_planner_term_is_the_vae_objective_on_the_first_step():
    loss = _loss(kl_weight=0.3)
    batch = _batch()
    torch.manual_seed(5)
    out = loss(batch)
    torch.manual_seed(5)
    first = batch[:, 0]
    terms = loss.planner.loss_terms(first["goal"], first)
    expected = terms["reconstruction_loss"].mean() + 0.3 * terms["kl_loss"].mean()
    torch.testing.assert_close(out["loss_planner"], expected)
    # the later steps of the window do not enter the planner term
    later = batch.clone()
    later[:, 1:] = _batch()[:, 1:]
    torch.manual_seed(5)
    torch.testing.assert_close(loss(later)["loss_planner"], expected)


def test_subgoal_targets_are_the_observations_h_steps_ahead_clamped_at_the_episode_end():
    source = SyntheticSource(num_episodes=6, length=30)
    horizon = 10
    buffer = make_replay_buffer(source, "subgoal", batch_size=256, seq_len=horizon, goal_horizon=horizon, seed=0)
    batch = buffer.sample()
    data = source.as_tensordict()
    anchors = source.episode_starts[batch["episode"][:, 0]] + batch["frame_index"][:, 0]
    last = source.episode_starts[batch["episode"][:, 0]] + source.episode_lengths[batch["episode"][:, 0]] - 1
    rows = torch.minimum(anchors + horizon, last)
    assert bool((anchors + horizon > last).any()) and bool((anchors + horizon <= last).any())
    shapes = {("observation", k): (d,) for k, d in OBS_SHAPES.items()}
    planner = SubgoalPlanner(shapes, shapes, latent_dim=2, hidden_dims=(8,), num_modes=2)
    loss = HBCLoss(planner, BCRNNLoss(make_actor(shapes, 7, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8}, goal_shapes=shapes)))
    torch.manual_seed(2)
    out = loss(batch)
    # the same planner term from the dataset rows t (condition) and min(t + H, last) (target)
    torch.manual_seed(2)
    target = TensorDict({k: data[k][rows] for k in shapes}, [len(rows)])
    condition = TensorDict({k: data[k][anchors] for k in shapes}, [len(rows)])
    terms = planner.loss_terms(target, condition)
    torch.testing.assert_close(out["loss_planner"], terms["reconstruction_loss"].mean() + 5e-4 * terms["kl_loss"].mean())
    torch.testing.assert_close(planner.flatten(batch["goal"][:, -1]), planner.flatten(target))


def test_actor_output_and_gradient_depend_on_the_goal():
    loss = _loss()
    batch = _batch()
    moved = batch.clone()
    moved.set(("goal", *POS), batch[("goal", *POS)] + 1.0)
    assert not torch.allclose(loss(batch)["loss_actor"], loss(moved)["loss_actor"])
    goal = batch[("goal", *POS)].clone().requires_grad_(True)
    batch.set(("goal", *POS), goal)
    (grad,) = torch.autograd.grad(loss(batch)["loss_actor"], goal)
    assert grad.abs().sum() > 0


def test_cascade_actor_follows_planner_samples_not_dataset_subgoals():
    loss = _loss(mode="cascade")
    batch = _batch()
    moved = batch.clone()
    moved.set(("goal", *POS), batch[("goal", *POS)] + 1.0)
    torch.manual_seed(0)
    first = loss(batch)["loss_actor"]
    torch.manual_seed(0)
    assert torch.allclose(first, loss(moved)["loss_actor"]), "the dataset subgoal is not the actor's goal"
    # the actor's goal is the planner's proposal, drawn after the planner term
    torch.manual_seed(0)
    loss.planner_loss(batch)
    proposal = loss.planner.propose(batch[:, 0])
    window = batch.clone()
    window.set(("goal", *POS), proposal.unsqueeze(1).expand(-1, batch.shape[1], -1))
    separate = HBCLoss(loss.planner, loss.actor_loss)
    assert torch.allclose(separate(window)["loss_actor"], first)


@pytest.mark.parametrize("mode", ["separate", "cascade"])
def test_each_term_reaches_only_its_own_network(mode):
    loss = _loss(mode=mode)
    out = loss(_batch())
    planner, actor = list(loss.planner.parameters()), list(loss.actor_network.parameters())
    for term, own, other in (("loss_planner", planner, actor), ("loss_actor", actor, planner)):
        grads = torch.autograd.grad(out[term], own + other, allow_unused=True, retain_graph=True)
        own_grads, other_grads = grads[: len(own)], grads[len(own) :]
        assert any(g is not None and g.abs().sum() > 0 for g in own_grads), term
        assert all(g is None or g.abs().sum() == 0 for g in other_grads), term


def _reaching_windows(num: int, horizon: int, generator: torch.Generator) -> TensorDict:
    """Straight-line episodes towards a random direction: a_t = d, s_{t+1} = s_t + 0.05 d.

    The action is (s_{t+H} - s_t) / (0.05 H): unknowable from s alone, given by the goal.
    """
    start = torch.randn(num, 1, 2, generator=generator)
    direction = torch.nn.functional.normalize(torch.randn(num, 1, 2, generator=generator), dim=-1)
    steps = torch.arange(horizon, dtype=torch.float32).view(1, -1, 1)
    obs = start + 0.05 * steps * direction
    goal = (start + 0.05 * horizon * direction).expand(num, horizon, 2)
    action = direction.expand(num, horizon, 2)
    mask = torch.ones(num, horizon, dtype=torch.bool)
    return TensorDict({POS: obs, ("goal", *POS): goal, "action": action, "mask": mask}, [num, horizon])


def test_actor_learns_to_follow_the_goal():
    generator = torch.Generator().manual_seed(0)
    loss = _loss(hidden=32)
    optimizer = torch.optim.Adam(loss.actor_network.parameters(), lr=3e-3)
    for _ in range(600):
        out = loss(_reaching_windows(32, 5, generator))
        optimizer.zero_grad()
        out["loss_actor"].backward()
        optimizer.step()
    test = _reaching_windows(256, 5, generator)
    shuffled = test.clone()
    shuffled.set(("goal", *POS), test[("goal", *POS)][torch.randperm(256, generator=generator)])
    with torch.no_grad():
        right, wrong = loss(test)["loss_actor"], loss(shuffled)["loss_actor"]
    assert right < 0.05, "the actor imitates the goal-directed actions"
    assert wrong > 5 * right, "and it does so through the goal"


def test_planner_learns_a_subgoal_map():
    # s_{t+H} = 2 s_t + 1: decoded prior samples must land on it
    generator = torch.Generator().manual_seed(0)
    planner = SubgoalPlanner(SHAPES, SHAPES, latent_dim=2, hidden_dims=(64,), num_modes=3)
    optimizer = torch.optim.Adam(planner.parameters(), lr=3e-3)
    for _ in range(300):
        obs = torch.randn(64, 2, generator=generator)
        terms = planner.loss_terms(TensorDict({POS: 2 * obs + 1}, [64]), TensorDict({POS: obs}, [64]))
        optimizer.zero_grad()
        (terms["reconstruction_loss"].mean() + 5e-4 * terms["kl_loss"].mean()).backward()
        optimizer.step()
    obs = torch.randn(256, 2, generator=generator)
    with torch.no_grad():
        error = (planner.propose(TensorDict({POS: obs}, [256])) - (2 * obs + 1)).square().mean()
    assert error < 0.05 * (2 * obs + 1).var(0).mean()
