"""IRISLoss: value transitions from subgoal windows, term isolation, subgoal scoring and learning."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from manipagents.data.replay import make_replay_buffer
from manipagents.data.splits import make_splits
from manipagents.losses import BCQLoss, BCRNNLoss
from manipagents.losses.iris import IRISLoss
from manipagents.modules import VAE, PerturbationActor, make_actor, make_qvalue_ensemble
from manipagents.modules.hierarchical import SubgoalPlanner, ValueGuidedPlanner
from tests.trainers.synthetic import SyntheticSource

POS = ("observation", "pos")
SHAPES = {POS: (2,)}


def _loss(hidden: int = 16, perturbation: bool = False, shapes=SHAPES, action_dim: int = 2) -> IRISLoss:
    planner = SubgoalPlanner(shapes, shapes, latent_dim=2, hidden_dims=(hidden,), num_modes=3)
    actor = make_actor(
        shapes, action_dim, head="deterministic", mlp_dims=(), rnn={"hidden_size": hidden}, goal_shapes=shapes
    )
    sampler = VAE(action_dim, shapes, latent_dim=2, encoder_dims=(hidden,), decoder_dims=(hidden,), output_squash="tanh")
    critic = make_qvalue_ensemble(shapes, action_dim, hidden_dims=(hidden,))
    perturb = PerturbationActor(shapes, action_dim, (hidden,)) if perturbation else None
    return IRISLoss(planner, BCRNNLoss(actor), BCQLoss(sampler, critic, perturb, kl_weight=0.5))


def _batch(b: int = 8, t: int = 4) -> TensorDict:
    return TensorDict(
        {
            POS: torch.randn(b, t, 2),
            ("goal", *POS): torch.randn(b, 1, 2).expand(b, t, 2),
            "action": torch.rand(b, t, 2) * 2 - 1,
            "mask": torch.ones(b, t, dtype=torch.bool),
            ("next", "reward"): torch.rand(b, t, 1),
            ("next", "terminated"): torch.rand(b, t, 1) < 0.3,
        },
        [b, t],
    )


def test_output_terms():
    out = _loss(perturbation=True)(_batch())
    expected = {
        "loss_planner", "loss_actor", "loss_value_action_sampler", "loss_value_qvalue", "loss_value_actor",
        "value_q_target", "value_q_pred", "value_kl_loss", "planner_kl_loss",
    }
    assert expected <= set(out.keys())
    assert all(v.ndim == 0 for v in out.values())
    assert IRISLoss.value_term("loss_qvalue") == "loss_value_qvalue" and IRISLoss.value_term("q_pred") == "value_q_pred"
    assert "loss_value_actor" not in _loss()(_batch()).keys()


def test_errors_name_what_is_missing():
    loss = _loss()
    with pytest.raises(ValueError, match="at least 2 steps"):
        loss(_batch(t=1))
    with pytest.raises(KeyError, match="reward"):
        loss(_batch().exclude(("next", "reward")))
    with pytest.raises(TypeError, match="BCQLoss"):
        IRISLoss(loss.planner, loss.actor_loss, loss.actor_loss)
    other = {("observation", "other"): (2,)}
    value = BCQLoss(VAE(2, other, latent_dim=2, encoder_dims=(4,), decoder_dims=(4,)), make_qvalue_ensemble(other, 2, hidden_dims=(4,)))
    with pytest.raises(ValueError, match="subgoals do not hold"):
        IRISLoss(loss.planner, loss.actor_loss, value)


def test_value_transitions_are_the_dataset_transitions_the_windows_start_with():
    source = SyntheticSource(num_episodes=6, length=30)
    data = source.as_tensordict()
    batch = make_replay_buffer(source, "subgoal", batch_size=512, seq_len=10, goal_horizon=10, seed=0).sample()
    shapes = {("observation", k): tuple(v.shape[1:]) for k, v in data["observation"].items()}
    loss = _loss(shapes=shapes, action_dim=7)
    transitions = loss.value_transitions(batch)
    anchors = source.episode_starts[batch["episode"][:, 0]] + batch["frame_index"][:, 0]
    is_last = source.next_index[anchors] == anchors
    assert bool(is_last.any()), "some windows start at an episode's last frame"
    assert transitions.batch_size == torch.Size([512])
    for key in shapes:
        torch.testing.assert_close(transitions[key], data[key][anchors])
        # the next frame, and the frame itself at an episode's end, as the dataset's next observation
        torch.testing.assert_close(transitions[("next", *key)], data[key][source.next_index[anchors]])
    torch.testing.assert_close(transitions["action"], data["action"][anchors])
    torch.testing.assert_close(transitions["next", "reward"], data["next", "reward"][anchors])
    assert torch.equal(transitions["next", "terminated"], data["next", "terminated"][anchors])


def test_value_terms_are_bcq_on_those_transitions():
    loss, batch = _loss(), _batch()
    torch.manual_seed(4)
    out = loss(batch)
    torch.manual_seed(4)
    loss.planner_loss(batch)  # the planner term draws first; the deterministic actor draws nothing
    value = loss.value_loss(loss.value_transitions(batch))
    for key in ("loss_action_sampler", "loss_qvalue", "q_target"):
        torch.testing.assert_close(out[IRISLoss.value_term(key)], value[key])


def test_each_term_reaches_only_its_own_network():
    loss = _loss(perturbation=True)
    value = loss.value_loss
    groups = {
        "loss_planner": list(loss.planner.parameters()),
        "loss_actor": list(loss.actor_network.parameters()),
        "loss_value_action_sampler": list(value.action_sampler_params.values(True, True)),
        "loss_value_qvalue": list(value.qvalue_network_params.values(True, True)),
        "loss_value_actor": list(value.actor_network_params.values(True, True)),
    }
    everything = [p for params in groups.values() for p in params]
    assert len({id(p) for p in everything}) == len(everything)
    out = loss(_batch())
    for term, own in groups.items():
        own_ids = {id(p) for p in own}
        grads = torch.autograd.grad(out[term], everything, allow_unused=True, retain_graph=True)
        reached = {id(p) for p, g in zip(everything, grads) if g is not None and g.abs().sum() > 0}
        assert reached and reached <= own_ids, term


def test_subgoals_are_scored_by_the_first_critic_at_the_subgoal():
    loss = _loss()
    critic = loss.value_loss.qvalue_network
    with torch.no_grad():  # Q_0(s, a) = s_0 (critic 1 is left random: it must not matter)
        for name, value in critic.params.items(True, True):
            value[0].zero_()
        critic.params["mlp", "0", "weight"][0, 0, 0] = 1.0
        critic.params["mlp", "0", "bias"][0, 0] = 10.0
        critic.params["mlp", "2", "weight"][0, 0, 0] = 1.0
        critic.params["mlp", "2", "bias"][0, 0] = -10.0
    subgoals = TensorDict({POS: torch.randn(5, 7, 2)}, [5, 7])
    torch.testing.assert_close(loss.state_value(num_action_samples=3)(subgoals), subgoals[POS][..., :1])
    high_level = ValueGuidedPlanner(loss.planner, loss.state_value(3), num_subgoals=30)
    condition = TensorDict({POS: torch.randn(5, 2)}, [5])
    torch.manual_seed(8)
    chosen = high_level.propose(condition)
    torch.manual_seed(8)
    candidates = loss.planner.sample(condition, 30)
    torch.testing.assert_close(chosen, candidates[torch.arange(5), candidates[..., 0].argmax(-1)])


class PairedSource:
    """Can-Paired in miniature: from the same start, one demonstration moves right and
    succeeds (terminal reward 1), its pair moves left and fails (no reward, truncated)."""

    def __init__(self, pairs: int = 20, length: int = 8, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        episodes = 2 * pairs
        self.root, self.num_episodes = "paired", episodes
        self.episode_lengths = torch.full((episodes,), length, dtype=torch.long)
        self.episode_starts = torch.arange(episodes) * length
        n = episodes * length
        frame = torch.arange(n) % length
        episode = torch.arange(n) // length
        last = frame == length - 1
        self.next_index = torch.where(last, torch.arange(n), torch.arange(n) + 1)
        start = 0.02 * torch.randn(pairs, 2, generator=g).repeat_interleave(2, 0)  # pairs share starts
        direction = torch.tensor([[1.0, 0.0], [-1.0, 0.0]]).repeat(pairs, 1)
        good = (episode % 2 == 0).unsqueeze(-1)
        pos = start[episode] + 0.1 * frame.unsqueeze(-1) * direction[episode]
        self._td = TensorDict(
            {
                POS: pos,
                "action": direction[episode],
                "episode": episode,
                "frame_index": frame,
                "is_init": (frame == 0).unsqueeze(-1),
                ("next", "reward"): (last.unsqueeze(-1) & good).float(),
                ("next", "terminated"): last.unsqueeze(-1) & good,
                ("next", "done"): last.unsqueeze(-1),
            },
            [n],
        )
        self.splits = make_splits(episodes, None, seed=0)
        self.filter_keys = {}

    def as_tensordict(self) -> TensorDict:
        return self._td


@pytest.mark.slow
def test_value_steers_subgoal_choice_towards_success_on_paired_data():
    torch.manual_seed(0)
    source = PairedSource()
    buffer = make_replay_buffer(source, "subgoal", batch_size=64, seq_len=3, goal_horizon=3, seed=0)
    loss = _loss(hidden=64)
    value = loss.value_loss
    groups = {
        "loss_planner": list(loss.planner.parameters()),
        "loss_value_action_sampler": list(value.action_sampler_params.values(True, True)),
        "loss_value_qvalue": list(value.qvalue_network_params.values(True, True)),
    }
    optimizers = {term: torch.optim.Adam(params, lr=3e-3) for term, params in groups.items()}
    updater = SoftUpdate(value, tau=0.05)
    for _ in range(800):
        out = loss(buffer.sample())
        for term, optimizer in optimizers.items():
            optimizer.zero_grad()
            out[term].backward(inputs=groups[term], retain_graph=True)
            optimizer.step()
        updater.step()
    starts = source.as_tensordict()[source.episode_starts][::2]
    condition = TensorDict({POS: starts[POS].repeat(10, 1)}, [200])
    loss.eval()
    hbc = loss.planner.propose(condition)
    iris = ValueGuidedPlanner(loss.planner, loss.state_value(10), num_subgoals=10).propose(condition)

    def right(subgoal: torch.Tensor) -> float:
        return float((subgoal[:, 0] > condition[POS][:, 0]).float().mean())

    assert 0.2 < right(hbc) < 0.8, "the planner proposes both outcomes, as the data does"
    assert right(iris) > 0.9, "the value picks the subgoals that lead to success"
