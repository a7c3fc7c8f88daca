"""The data-parallel step: one backward of every group's terms through `DistributedDataParallel`
gives each optimiser group exactly the gradient of its own terms, for every offline algorithm."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from manipagents.data.replay import make_replay_buffer
from manipagents.trainers import OfflineTrainer, get_preset
from manipagents.trainers.config import apply_overrides
from manipagents.trainers.distributed import DistributedContext
from manipagents.trainers.offline import build_parts, data_spec, observation_keys
from manipagents.trainers.run_setup import seed_everything

from .synthetic import SyntheticSource

HIERARCHY = ["algo.planner.hidden_dims=[16]", "algo.actor.rnn.hidden_size=16"]
VALUE = ["algo.value.critic_dims=[16]", "algo.value.vae_dims=[16]", "algo.value.actor_dims=[16]"]
TINY = {
    "bc/low_dim/ph": ["algo.actor.mlp_dims=[16]"],
    "bc_rnn/low_dim/ph": ["algo.rnn.hidden_size=16"],
    "bcq/low_dim/mg": ["algo.critic_dims=[16]", "algo.vae_dims=[16]", "algo.actor_dims=[16]", "algo.perturbation=true"],
    "cql/low_dim/ph": ["algo.critic_dims=[16]", "algo.actor_dims=[16]"],
    "hbc/low_dim/ph": HIERARCHY,
    "iris/low_dim/mg": [*HIERARCHY, *VALUE, "algo.value.perturbation=true"],
}


@pytest.fixture
def one_process_group():
    """A gloo group of one process, so that the trainer wraps its loss in `DistributedDataParallel`."""
    dist.init_process_group("gloo", store=dist.HashStore(), rank=0, world_size=1)
    try:
        yield
    finally:
        dist.destroy_process_group()


def _parts(preset: str, source: SyntheticSource):
    config = apply_overrides(get_preset(preset), TINY[preset])
    spec = data_spec(source, observation_keys(config, source))
    seed_everything(0)
    return config, spec, build_parts(config, spec, source, torch.device("cpu"))


def _per_group_gradients(parts, batch) -> dict[int, torch.Tensor]:
    """Reference: each group's terms differentiated with respect to that group's parameters only."""
    out = parts.loss(batch)
    grads = {}
    for group in parts.optimizers:
        total = sum(out.get(key) for key in group.loss_keys)
        values = torch.autograd.grad(total, group.parameters, retain_graph=True, allow_unused=True)
        grads.update({id(p): torch.zeros_like(p) if g is None else g for p, g in zip(group.parameters, values)})
    return grads


@pytest.mark.parametrize("preset", sorted(TINY))
def test_one_ddp_backward_equals_the_per_group_gradients(preset, one_process_group):
    source = SyntheticSource()
    config, spec, reference_parts = _parts(preset, source)
    buffer = make_replay_buffer(
        source, reference_parts.sample_kind, batch_size=8, keys=reference_parts.sample_keys(source), seed=0,
        **reference_parts.sampler_kwargs,
    )
    batch = buffer.sample()
    torch.manual_seed(1)  # the losses that sample (BCQ, CQL, IRIS) draw the same noise in both paths
    expected = _per_group_gradients(reference_parts, batch)

    _, _, parts = _parts(preset, source)  # same seed: the same weights and counters
    trainer = OfflineTrainer(config, parts, spec, train_buffer=None)
    assert isinstance(trainer.model, DistributedDataParallel)
    torch.manual_seed(1)
    trainer.backward(batch)
    reference_params = [p for group in reference_parts.optimizers for p in group.parameters]
    params = [p for group in parts.optimizers for p in group.parameters]
    assert len(params) == len(reference_params) and len(parts.optimizers) == len(reference_parts.optimizers)
    for group, reference_group in zip(parts.optimizers, reference_parts.optimizers):
        for p, reference in zip(group.parameters, reference_group.parameters):
            assert p.grad is not None, f"{group.name}: a parameter got no gradient (DDP needs every one)"
            torch.testing.assert_close(p.grad, expected[id(reference)], rtol=1e-5, atol=1e-6, msg=group.name)
    assert any(expected[id(p)].abs().sum() > 0 for p in reference_params)
    trainer.backward(batch)  # the reducer finished the previous step: a second step is accepted


def test_single_process_runs_train_the_bare_loss():
    source = SyntheticSource()
    config, spec, parts = _parts("bc/low_dim/ph", source)
    assert OfflineTrainer(config, parts, spec, train_buffer=None, context=DistributedContext()).model is parts.loss
