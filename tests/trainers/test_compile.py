"""`train.compile`: for every offline algorithm a compiled step equals the eager step, and the
compiled step stops recompiling after the first steps.

Inductor's code generation (C++ compiled with the system compiler) takes minutes per
model on a 2-core machine, so every algorithm is compiled with the `aot_eager` backend
(Dynamo's capture, graph breaks and guards, and AOTAutograd's forward and backward graphs,
run by eager kernels) and BC with inductor as well, which `train.compile` uses.
"""

from __future__ import annotations

import functools

import pytest
import torch
import torch._dynamo.utils
import torch._inductor.config

from manipagents.data.replay import make_replay_buffer
from manipagents.trainers import OfflineTrainer, get_preset
from manipagents.trainers.config import ConfigError, apply_overrides
from manipagents.trainers.offline import build_parts, data_spec, observation_keys
from manipagents.trainers.run_setup import seed_everything

from .synthetic import SyntheticSource

TINY = {
    "bc": ["algo.actor.mlp_dims=[16]"],
    "bc_rnn": ["algo.rnn.hidden_size=16"],
    "hbc": ["algo.planner.hidden_dims=[16]", "algo.actor.rnn.hidden_size=16"],
    "iris": [
        "algo.planner.hidden_dims=[16]", "algo.actor.rnn.hidden_size=16",
        "algo.value.critic_dims=[16]", "algo.value.vae_dims=[16]", "algo.value.actor_dims=[16]",
    ],
    "bcq": ["algo.critic_dims=[16]", "algo.vae_dims=[16]", "algo.actor_dims=[16]", "algo.perturbation=true"],
    "cql": ["algo.critic_dims=[16]", "algo.actor_dims=[16]"],
}
STEPS = 4  # the first step is eager (it checks the loss terms), the second compiles


def _trainer(name: str, source: SyntheticSource, compile: bool) -> OfflineTrainer:
    config = apply_overrides(get_preset(f"{name}/low_dim/ph"), [*TINY[name], "train.batch_size=8", f"train.compile={compile}"])
    spec = data_spec(source, observation_keys(config, source))
    seed_everything(0)
    parts = build_parts(config, spec, source, torch.device("cpu"))
    buffer = make_replay_buffer(
        source, parts.sample_kind, batch_size=8, keys=parts.sample_keys(source), seed=0, **parts.sampler_kwargs
    )
    parts.loss.train()
    return OfflineTrainer(config, parts, spec, train_buffer=buffer)


def _run(trainer: OfflineTrainer, batches: list) -> list[dict[str, torch.Tensor]]:
    """The loss entries and the parameters after each step, with the same random draws for
    every trainer."""
    torch.manual_seed(1)
    history = []
    for batch in batches:
        out = trainer.optimize(batch)
        params = {k: v.detach().clone() for k, v in trainer.parts.loss.state_dict().items()}
        history.append(({k: v.clone() for k, v in out.items(True, True)}, params, _graphs()))
    return history


def _graphs() -> int:
    """Graphs Dynamo has compiled so far in this process (a recompile adds one)."""
    return torch._dynamo.utils.counters["stats"]["unique_graphs"]


CASES = [(name, "aot_eager") for name in sorted(TINY)] + [("bc", "inductor")]


@pytest.fixture(scope="module", params=CASES, ids=[f"{name}-{backend}" for name, backend in CASES])
def runs(request):
    """(algorithm, eager history, compiled history) over the same batches from the same init."""
    name, backend = request.param
    torch._dynamo.reset()
    source = SyntheticSource()
    eager = _trainer(name, source, compile=False)
    batches = [eager.train_buffer.sample() for _ in range(STEPS)]
    with pytest.MonkeyPatch.context() as patch:
        if backend != "inductor":
            patch.setattr(torch, "compile", functools.partial(torch.compile, backend=backend))
        # inductor draws random numbers as eager PyTorch does, so both steps sample alike
        with torch._inductor.config.patch(fallback_random=True):
            compiled = _run(_trainer(name, source, compile=True), batches)
    return name, _run(eager, batches), compiled


@pytest.mark.slow
def test_a_compiled_step_equals_the_eager_step(runs):
    name, eager, compiled = runs
    for step, ((out_e, params_e, _), (out_c, params_c, _)) in enumerate(zip(eager, compiled), 1):
        assert out_e.keys() == out_c.keys()
        for key, value in out_e.items():
            torch.testing.assert_close(out_c[key], value, rtol=1e-4, atol=1e-5, msg=f"{name} step {step}: {key}")
        for key, value in params_e.items():
            torch.testing.assert_close(params_c[key], value, rtol=1e-4, atol=1e-5, msg=f"{name} step {step}: {key}")


@pytest.mark.slow
def test_no_recompiles_after_the_first_steps(runs):
    name, _, compiled = runs
    graphs = [count for _, _, count in compiled]
    assert graphs[1] > graphs[0], f"{name}: the second step compiled nothing"
    assert graphs[-1] == graphs[1], f"{name}: steps 3-{STEPS} compiled {graphs[-1] - graphs[1]} more graph(s)"


def test_compile_mode_is_checked():
    with pytest.raises(ConfigError, match="compile_mode"):
        apply_overrides(get_preset("bc/low_dim/ph"), ["train.compile_mode=fastest"])
