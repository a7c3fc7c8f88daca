"""Every loss declares what it reads (`in_keys`) and what it returns (`out_keys`), TorchRL's convention."""

import pytest
import torch
from tensordict import TensorDict

from manipagents.losses import BCLoss, BCQLoss, BCRNNLoss, CQLLoss, HBCLoss, IRISLoss
from manipagents.modules import VAE, PerturbationActor, make_actor, make_qvalue_ensemble, make_tanh_gaussian_actor
from manipagents.modules.hierarchical import SubgoalPlanner

pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")

OBS = ("observation", "pos")
SHAPES = {OBS: (3,)}


def _transitions(n: int = 6) -> TensorDict:
    return TensorDict(
        {OBS: torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1, ("next", *OBS): torch.randn(n, 3),
         ("next", "reward"): torch.rand(n, 1), ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
         "unused": torch.zeros(n, 1)},
        [n],
    )


def _windows(b: int = 3, t: int = 4) -> TensorDict:
    return TensorDict(
        {OBS: torch.randn(b, t, 3), ("goal", *OBS): torch.randn(b, 1, 3).expand(b, t, 3),
         "action": torch.rand(b, t, 2) * 2 - 1, "mask": torch.ones(b, t, dtype=torch.bool),
         ("next", "reward"): torch.zeros(b, t, 1), ("next", "terminated"): torch.zeros(b, t, 1, dtype=torch.bool),
         "unused": torch.zeros(b, t, 1)},
        [b, t],
    )


def _hierarchy():
    planner = SubgoalPlanner(SHAPES, SHAPES, latent_dim=2, hidden_dims=(8,), num_modes=2)
    actor = make_actor(SHAPES, 2, head="deterministic", mlp_dims=(), rnn={"hidden_size": 8}, goal_shapes=SHAPES)
    return planner, BCRNNLoss(actor)


def _bcq(actor: bool = True) -> BCQLoss:
    vae = VAE(2, SHAPES, latent_dim=2, encoder_dims=(8,), decoder_dims=(8,), output_squash="tanh")
    perturb = PerturbationActor(SHAPES, 2, (8,)) if actor else None
    return BCQLoss(vae, make_qvalue_ensemble(SHAPES, 2, hidden_dims=(8,)), perturb)


LOSSES = {
    "bc": (lambda: BCLoss(make_actor(SHAPES, 2, mlp_dims=(8,))), lambda: _transitions()),
    "bc_deterministic": (lambda: BCLoss(make_actor(SHAPES, 2, head="deterministic", mlp_dims=(8,)), l1_weight=0.5), lambda: _transitions()),
    "bc_rnn": (lambda: BCRNNLoss(make_actor(SHAPES, 2, mlp_dims=(), rnn={"hidden_size": 8})), lambda: _windows()),
    "bcq": (_bcq, _transitions),
    "bcq_no_actor": (lambda: _bcq(actor=False), _transitions),
    "cql": (lambda: CQLLoss(make_tanh_gaussian_actor(SHAPES, 2, (8,)), make_qvalue_ensemble(SHAPES, 2, hidden_dims=(8,))), _transitions),
    "cql_fixed_weight": (
        lambda: CQLLoss(make_tanh_gaussian_actor(SHAPES, 2, (8,)), make_qvalue_ensemble(SHAPES, 2, hidden_dims=(8,)), lagrange_threshold=None),
        _transitions,
    ),
    "hbc": (lambda: HBCLoss(*_hierarchy()), _windows),
    "iris": (lambda: IRISLoss(*_hierarchy(), _bcq()), _windows),
}


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_out_keys_are_exactly_the_returned_entries(name):
    make_loss, make_batch = LOSSES[name]
    loss = make_loss()
    out = loss(make_batch())
    assert sorted(out.keys()) == sorted(loss.out_keys)


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_in_keys_are_enough_and_each_one_is_needed(name):
    make_loss, make_batch = LOSSES[name]
    loss = make_loss()
    batch = make_batch()
    assert "unused" not in loss.in_keys
    torch.manual_seed(0)
    full = loss(batch)
    torch.manual_seed(0)
    selected = loss(batch.select(*loss.in_keys, strict=False))
    for key in full.keys():
        torch.testing.assert_close(selected[key], full[key])
    for key in loss.in_keys:
        if key in batch.keys(True, True) and key not in ("is_init",):
            with pytest.raises((KeyError, RuntimeError)):
                loss(batch.exclude(key))


def test_transition_losses_read_both_ends_of_the_transition():
    keys = _bcq().in_keys
    assert {OBS, "action", ("next", *OBS), ("next", "reward"), ("next", "terminated")} == set(keys)
    loss = _bcq()
    loss.set_keys(terminated="done")
    assert ("next", "done") in loss.in_keys and ("next", "terminated") not in loss.in_keys
