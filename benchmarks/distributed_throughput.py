"""Offline data parallelism: gradient steps/s with 1 vs 2 `torchrun` processes at a fixed per-process batch.

Two models on low-dim Lift-shaped data (the dataset of `train_throughput.py`), batch 100
per process:

* BC-RNN-GMM (`bc_rnn/low_dim/ph`): 2-layer LSTM with 400 units, windows of 10 steps,
  one optimiser;
* BCQ (`bcq/low_dim/ph`): MLP critic ensemble, VAE action sampler, three optimisers.

For each model, launches alternate between `torchrun --nproc-per-node=1` and
`--nproc-per-node=2` (`--rdzv-backend=c10d` on a loopback endpoint, gloo, one thread per
process). Every rank builds its trainer the way `train` does (weights from the run's
seed, its own sampler seed, the loss wrapped in `DistributedDataParallel` when there are
2 ranks) and times `trainer.optimize(buffer.sample())` in rounds, split into sampling,
`trainer.backward` (forward and backward, with the gradient all-reduce that DDP
overlaps with it) and `trainer.apply_gradients` (optimiser steps, target updates).
Medians over all rounds of all launches are printed.

* scaling efficiency = (2 processes' samples/s) / (2 x one process's samples/s), which is
  the ratio of the per-process step rates since the per-process batch is fixed;
* where the overhead goes: the phase times at 1 and 2 processes, and one gloo all-reduce
  of a flat tensor the size of the whole gradient, timed alone (what the communication
  would cost if none of it were hidden behind the backward pass);
* the anchor, in alternating rounds of the same 2-process launches: the hand-written
  path DDP replaces (each optimiser group's terms back-propagated into its own
  parameters with `inputs=`, then one flat all-reduce of all gradients per dtype).

Run: `python benchmarks/distributed_throughput.py [--launches 2] [--rounds 3] [--steps 20]
[--out benchmarks/results/distributed_throughput-DATE.txt]`.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
BATCH = 100
MODELS = {"bc_rnn_gmm (LSTM)": "bc_rnn/low_dim/ph", "bcq (MLP, 3 optimisers)": "bcq/low_dim/ph"}
PHASES = ("sample", "backward", "apply")


# ---------------------------------------------------------------------- worker (one rank)


def hand_written_step(trainer, batch) -> None:
    """The anchor: per-group backward with `inputs=`, then one flat all-reduce per dtype, then the steps."""
    import torch.distributed as dist
    from torch._utils import _flatten_dense_tensors, _unflatten_dense_tensors

    out = trainer.parts.loss(batch)
    groups = trainer.parts.optimizers
    for group in groups:
        group.optimizer.zero_grad(set_to_none=True)
    for index, group in enumerate(groups):
        total = sum(out.get(key) for key in group.loss_keys)
        torch.autograd.backward(total, inputs=group.parameters, retain_graph=index < len(groups) - 1)
    by_dtype: dict[torch.dtype, list[torch.Tensor]] = {}
    for group in groups:
        for p in group.parameters:
            by_dtype.setdefault(p.grad.dtype, []).append(p.grad)
    for grads in by_dtype.values():
        flat = _flatten_dense_tensors(grads)
        dist.all_reduce(flat)
        flat.div_(dist.get_world_size())
        for grad, reduced in zip(grads, _unflatten_dense_tensors(flat, grads)):
            grad.copy_(reduced)
    trainer.apply_gradients()


def timed_rounds(trainer, buffer, steps: int, rounds: int, *, anchor: bool) -> dict[str, list[float]]:
    """Milliseconds per step of every phase (and of the anchor's whole step), one entry per round;
    with the anchor, the two paths alternate and take turns going first."""
    times: dict[str, list[float]] = {name: [] for name in (*PHASES, "step", "anchor_step")}
    for _ in range(3):  # warm up both paths
        trainer.optimize(buffer.sample())
        if anchor:
            hand_written_step(trainer, buffer.sample())

    def ours() -> None:
        phase = dict.fromkeys(PHASES, 0.0)
        start = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            batch = buffer.sample()
            t1 = time.perf_counter()
            trainer.backward(batch)
            t2 = time.perf_counter()
            trainer.apply_gradients()
            t3 = time.perf_counter()
            phase["sample"] += t1 - t0
            phase["backward"] += t2 - t1
            phase["apply"] += t3 - t2
        times["step"].append((time.perf_counter() - start) / steps * 1e3)
        for name in PHASES:
            times[name].append(phase[name] / steps * 1e3)

    def hand_written() -> None:
        start = time.perf_counter()
        for _ in range(steps):
            hand_written_step(trainer, buffer.sample())
        times["anchor_step"].append((time.perf_counter() - start) / steps * 1e3)

    for index in range(rounds):
        paths = (ours, hand_written) if anchor else (ours,)
        for path in paths if index % 2 == 0 else paths[::-1]:
            path()
    return times


def all_reduce_alone_ms(numel: int, reps: int = 20) -> float:
    """Median milliseconds of one gloo all-reduce of `numel` float32 values."""
    import torch.distributed as dist

    flat = torch.randn(numel)
    dist.all_reduce(flat)
    samples = []
    for _ in range(reps):
        dist.barrier()
        start = time.perf_counter()
        dist.all_reduce(flat)
        samples.append((time.perf_counter() - start) * 1e3)
    return statistics.median(samples)


def worker(args: argparse.Namespace) -> None:
    torch.set_num_threads(1)
    from manipagents.data import load_lerobot
    from manipagents.data.replay import make_replay_buffer
    from manipagents.trainers import OfflineTrainer, apply_overrides, get_preset
    from manipagents.trainers.distributed import init_distributed
    from manipagents.trainers.offline import _replicated_parts, data_spec, observation_keys
    from manipagents.trainers.run_setup import derive_seed

    context, _ = init_distributed("cpu")
    device = torch.device("cpu")
    source = load_lerobot(args.data, cache_dir=args.cache)
    config = apply_overrides(get_preset(args.preset), [f"train.batch_size={BATCH}"])
    spec = data_spec(source, observation_keys(config, source))
    parts = _replicated_parts(config, spec, source, device, context, init_weights=False)
    buffer = make_replay_buffer(
        source, parts.sample_kind, batch_size=BATCH, keys=parts.sample_keys(source),
        seed=derive_seed(config.seed, 1, context.rank), **parts.sampler_kwargs,
    )
    trainer = OfflineTrainer(config, parts, spec, train_buffer=buffer, context=context, device=device)
    times = timed_rounds(trainer, buffer, args.steps, args.rounds, anchor=context.enabled)
    numel = sum(p.numel() for group in parts.optimizers for p in group.parameters)
    result = {"times": times, "numel": numel, "world_size": context.world_size}
    if context.enabled:
        result["all_reduce_alone_ms"] = all_reduce_alone_ms(numel)
    gathered = context.all_gather_object(result)
    if context.is_main:
        Path(args.result).write_text(json.dumps(gathered))


# ---------------------------------------------------------------------- launcher


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(nprocs: int, preset: str, data: Path, cache: Path, args: argparse.Namespace) -> list[dict]:
    result = Path(tempfile.mkstemp(suffix=".json")[1])
    command = [
        sys.executable, "-m", "torch.distributed.run", "--nnodes=1", f"--nproc-per-node={nprocs}",
        "--rdzv-backend=c10d", f"--rdzv-endpoint=127.0.0.1:{free_port()}", "--local-addr=127.0.0.1",
        "--max-restarts=0", str(Path(__file__).resolve()), "--worker", "--preset", preset, "--data", str(data),
        "--cache", str(cache), "--steps", str(args.steps), "--rounds", str(args.rounds), "--result", str(result),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo"}
    subprocess.run(command, check=True, env=env, timeout=900)
    return json.loads(result.read_text())


def median_over(launches: list[list[dict]], key: str) -> float:
    """Median over launches, ranks and rounds of one timing."""
    return statistics.median(v for ranks in launches for rank in ranks for v in rank["times"][key])


def report(model: str, one: list[list[dict]], two: list[list[dict]]) -> list[str]:
    step1, step2, anchor = (median_over(one, "step"), median_over(two, "step"), median_over(two, "anchor_step"))
    alone = statistics.median(rank["all_reduce_alone_ms"] for ranks in two for rank in ranks)
    numel = one[0][0]["numel"]
    lines = [
        f"\n{model}: batch {BATCH} per process, {numel:,} gradient values ({4 * numel / 2**20:.1f} MiB float32)",
        f"  {'':<34} {'steps/s':>9} {'samples/s':>10} {'ms/step':>8}" + "".join(f" {p + ' ms':>12}" for p in PHASES),
    ]
    for label, launches, step in (("1 process", one, step1), ("2 processes, DDP", two, step2)):
        phases = "".join(f" {median_over(launches, p):>12.2f}" for p in PHASES)
        lines.append(f"  {label:<34} {1e3 / step:>9.2f} {launches[0][0]['world_size'] * BATCH * 1e3 / step:>10.0f} {step:>8.2f}{phases}")
    lines.append(f"  {'2 processes, hand-written anchor':<34} {1e3 / anchor:>9.2f} {2 * BATCH * 1e3 / anchor:>10.0f} {anchor:>8.2f}")
    lines += [
        f"  scaling efficiency (2 procs' samples/s / 2 x one's): {step1 / step2:.2f}",
        f"  DDP vs hand-written anchor (2 procs, alternating rounds): {anchor / step2:.2f}x the anchor's steps/s",
        f"  overhead of the 2nd process per step: {step2 - step1:+.2f} ms, of which backward (incl. the all-reduce "
        f"not hidden) {median_over(two, 'backward') - median_over(one, 'backward'):+.2f} ms; "
        f"one all-reduce of the whole gradient alone: {alone:.2f} ms",
    ]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--launches", type=int, default=2, help="torchrun launches per model and process count")
    parser.add_argument("--rounds", type=int, default=3, help="timed rounds per launch")
    parser.add_argument("--steps", type=int, default=20, help="gradient steps per round")
    parser.add_argument("--out", "--output", dest="out", type=Path,
                        help="also write the report (with provenance) to this file")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--preset", help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--cache", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args)

    sys.path.insert(0, str(HERE))
    from provenance import recorded

    with recorded(args.out, extra="gloo, 1 thread per process"):
        measure(args)


def measure(args: argparse.Namespace) -> None:
    """Alternate 1- and 2-process launches of every model; print each model's report."""
    from train_throughput import write_dataset

    from manipagents.data import load_lerobot

    tmp = Path(tempfile.mkdtemp(prefix="distributed_throughput_"))
    data, cache = write_dataset(tmp / "lift_synthetic"), tmp / "cache"
    load_lerobot(data, cache_dir=cache)  # converted once: the workers open the cached copy
    for model, preset in MODELS.items():
        one, two = [], []
        for _ in range(args.launches):  # alternate 1- and 2-process launches
            one.append(launch(1, preset, data, cache, args))
            two.append(launch(2, preset, data, cache, args))
        print("\n".join(report(model, one, two)), flush=True)


if __name__ == "__main__":
    main()
