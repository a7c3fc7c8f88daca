"""Training throughput: gradient steps/s of our trainer step vs robomimic 0.3.0 vs a bare PyTorch step.

Two models of the robomimic paper on low-dim Lift-shaped data (19-D observation in
robomimic's four keys, 7-D actions), batch 100:

* BC-RNN-GMM: 2-layer LSTM with 400 units, windows of 10 steps, GMM head with 5 modes
  (Table 8);
* BC-GMM: MLP [1024, 1024], GMM head with 5 modes (Table 6).

For each model, in alternating rounds on the same torch and thread count:

* ours: what :class:`~manipagents.trainers.OfflineTrainer` runs per gradient step on a
  batch, ``trainer.optimize(batch)`` — the loss module, fused Adam, PyTorch's native LSTM
  kernels on CPU (:mod:`manipagents.trainers.cores`) — on a batch sampled once, like the
  robomimic and bare steps below;
* ours + sampling: ``trainer.optimize(buffer.sample())``, the step with its data: the
  replay buffer over a LeRobot dataset written to disk and memory-mapped;
* compiled: the same with ``train.compile=true`` (loss forward and backward and the
  optimiser step through ``torch.compile``; it compiles during the warm-up, and the
  compile time is printed);
* ours, bf16 cores (BC-RNN only): the same with ``train.precision=bf16`` (the LSTM in
  bfloat16 autocast, head, loss and optimiser in float32); on a CPU without bfloat16
  matrix support this row is left out and "bf16: unsupported on this CPU" is printed;
* robomimic: ``algo.train_on_batch(algo.process_batch_for_training(batch))`` on a
  preallocated batch (robomimic's data loading is not timed);
* bare: plain ``nn.LSTM`` (PyTorch's native CPU kernels) / ``nn.Sequential`` + linear
  GMM head + closed-form GMM NLL + fused Adam on a preallocated batch — these networks
  in eager PyTorch with nothing around them. Ours can be faster: its LSTM is
  :class:`manipagents.modules.LSTM`, whose CPU training passes run a layer kernel of
  their own.

The data-loading share is ``buffer.sample()`` time over the time of ours + sampling;
``1 - bare / ours`` is TensorDict and loss-module bookkeeping, less what our LSTM kernel
saves over ``nn.LSTM``. Medians over rounds are printed (wall clock, and process CPU time
which is less sensitive to other load on the machine).

Run: ``python benchmarks/train_throughput.py [--threads 2] [--rounds 5] [--device cpu]
[--out benchmarks/results/train_throughput-DATE.txt]`` (robomimic is imported if
installed: ``pip install robomimic==0.3.0 six``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import recorded  # noqa: E402

LOW_DIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
OBS_DIM = sum(LOW_DIM.values())
ACTION_DIM, BATCH, SEQ, MODES = 7, 100, 10, 5
MODELS = {
    "bc_rnn_gmm": {"preset": "bc_rnn/low_dim/ph", "rnn": True, "steps": 10},
    "bc_gmm": {"preset": "bc/low_dim/ph", "rnn": False, "steps": 60},
}


def write_dataset(root: Path, episodes: int = 100, length: int = 150, seed: int = 0) -> Path:
    """A LeRobot v3.0 dataset of smooth random Lift-shaped trajectories."""
    from manipagents.data import LeRobotWriter

    features = {f"observation.{k}": {"dtype": "float32", "shape": (d,)} for k, d in LOW_DIM.items()}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,)}
    features["next.reward"] = {"dtype": "float32", "shape": (1,)}
    features["next.done"] = {"dtype": "bool", "shape": (1,)}
    rng = np.random.default_rng(seed)
    writer = LeRobotWriter(root, fps=20, features=features)
    for _ in range(episodes):
        frames = {f"observation.{k}": np.cumsum(rng.normal(0, 0.01, (length, d)), 0).astype(np.float32) for k, d in LOW_DIM.items()}
        frames["action"] = rng.uniform(-1, 1, (length, ACTION_DIM)).astype(np.float32)
        frames["next.reward"] = np.zeros((length, 1), np.float32)
        frames["next.done"] = np.zeros((length, 1), bool)
        frames["next.done"][-1] = True
        writer.add_episode(frames, task="lift the cube")
    return writer.finalize()


def ours(
    source, preset: str, device: torch.device, *overrides: str
) -> tuple[Callable[[], None], Callable[[], None], Callable[[], None]]:
    """(one trainer step on a batch sampled once, one step including sampling, one sampling
    call) for ``preset``; each step's ``trainer`` attribute is the trainer."""
    from manipagents.data.replay import make_replay_buffer
    from manipagents.trainers import OfflineTrainer, apply_overrides, get_preset
    from manipagents.trainers.offline import build_parts, data_spec, observation_keys

    config = apply_overrides(get_preset(preset), [f"train.batch_size={BATCH}", *overrides])
    spec = data_spec(source, observation_keys(config, source))
    torch.manual_seed(0)
    parts = build_parts(config, spec, source, device)
    buffer = make_replay_buffer(
        source, parts.sample_kind, batch_size=BATCH, keys=parts.sample_keys(source), seed=0, device=device, **parts.sampler_kwargs
    )
    trainer = OfflineTrainer(config, parts, spec, train_buffer=buffer, device=device)
    batch = buffer.sample()
    step = lambda: trainer.optimize(batch)  # noqa: E731
    sampled_step = lambda: trainer.optimize(buffer.sample())  # noqa: E731
    step.trainer = sampled_step.trainer = trainer
    return step, sampled_step, buffer.sample


def robomimic_step(rnn: bool, device: torch.device, batch_size: int = BATCH) -> Callable[[], None]:
    """robomimic 0.3.0's BC-RNN-GMM / BC-GMM ``train_on_batch`` on a preallocated batch."""
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.algo import algo_factory
    from robomimic.config import config_factory

    config = config_factory("bc")
    with config.unlocked():
        config.observation.modalities.obs.low_dim = list(LOW_DIM)
        config.algo.gmm.enabled = True
        config.algo.gmm.num_modes = MODES
        config.train.batch_size = batch_size
        if rnn:
            config.algo.rnn.enabled = True
            config.algo.rnn.hidden_dim = 400
            config.algo.rnn.num_layers = 2
            config.algo.rnn.horizon = SEQ
            config.algo.actor_layer_dims = ()
            config.train.seq_length = SEQ
    ObsUtils.initialize_obs_utils_with_config(config)
    shapes = OrderedDict((k, (d,)) for k, d in LOW_DIM.items())
    torch.manual_seed(0)
    algo = algo_factory("bc", config, shapes, ACTION_DIM, device)
    t = SEQ if rnn else 1
    batch = {
        "obs": {k: torch.randn(batch_size, t, d) for k, d in LOW_DIM.items()},
        "actions": torch.rand(batch_size, t, ACTION_DIM) * 2 - 1,
    }
    return lambda: algo.train_on_batch(algo.process_batch_for_training(batch), epoch=0)


def bare_step(rnn: bool, device: torch.device) -> Callable[[], None]:
    """Plain torch modules of the same shapes, closed-form GMM NLL, fused Adam, and the
    same LSTM kernels as ours (PyTorch's native ones on CPU)."""
    torch.manual_seed(0)
    out_dim = MODES * (2 * ACTION_DIM + 1)
    with device:
        if rnn:
            core = nn.LSTM(OBS_DIM, 400, 2, batch_first=True)
            head = nn.Linear(400, out_dim)

            def body(x: torch.Tensor) -> torch.Tensor:
                torch.backends.mkldnn.enabled = device.type != "cpu"
                features = core(x)[0]
                torch.backends.mkldnn.enabled = True
                return head(features)

            params = [*core.parameters(), *head.parameters()]
            shape = (BATCH, SEQ)
        else:
            mlp = nn.Sequential(nn.Linear(OBS_DIM, 1024), nn.ReLU(), nn.Linear(1024, 1024), nn.ReLU(), nn.Linear(1024, out_dim))
            body, params, shape = mlp, list(mlp.parameters()), (BATCH,)
        x = torch.randn(*shape, OBS_DIM)
        a = torch.rand(*shape, ACTION_DIM) * 2 - 1
    optimizer = torch.optim.Adam(params, lr=1e-4, fused=True)
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def step() -> None:
        raw = body(x)
        k, d = MODES, ACTION_DIM
        loc, scale, logits = raw.split((k * d, k * d, k), -1)
        loc = torch.tanh(loc).unflatten(-1, (k, d))
        scale = (nn.functional.softplus(scale) + 1e-4).unflatten(-1, (k, d))
        z = (a.unsqueeze(-2) - loc) / scale
        component = -(0.5 * z.square() + scale.log()).sum(-1) - d * half_log_2pi
        nll = -torch.logsumexp(component + torch.log_softmax(logits, -1), -1).mean()
        optimizer.zero_grad(set_to_none=True)
        nll.backward()
        optimizer.step()

    return step


def measure(methods: dict[str, Callable[[], None]], steps: int, rounds: int, device: torch.device) -> dict[str, dict[str, float]]:
    """Median wall and CPU milliseconds per call of every method, in alternating rounds."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for fn in methods.values():  # warm up (the compiled step compiles on its second call)
        for _ in range(3):
            fn()
    sync()
    if "compiled" in methods:
        print(f"compile time {methods['compiled'].trainer.compile_seconds:.1f} s (first compiled step)")
    wall: dict[str, list[float]] = {name: [] for name in methods}
    cpu: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(rounds):
        for name, fn in methods.items():
            n = steps * 20 if name == "data" else steps
            w, c = time.perf_counter(), time.process_time()
            for _ in range(n):
                fn()
            sync()
            wall[name].append((time.perf_counter() - w) / n * 1e3)
            cpu[name].append((time.process_time() - c) / n * 1e3)
    return {name: {"wall_ms": statistics.median(wall[name]), "cpu_ms": statistics.median(cpu[name])} for name in methods}


def report(model: str, times: dict[str, dict[str, float]]) -> list[str]:
    lines = [f"\n{model}: batch {BATCH}" + (f", windows of {SEQ}" if "rnn" in model else ""), ""]
    lines.append(f"  {'method':<22} {'steps/s':>9} {'ms/step':>9} {'CPU ms':>9} {'vs robomimic':>13} {'vs bare':>9}")
    ref, bare = times.get("robomimic"), times["bare"]
    for name, t in times.items():
        if name == "data":
            continue
        vs_ref = f"{ref['wall_ms'] / t['wall_ms']:.2f}x" if ref else "n/a"
        lines.append(
            f"  {name:<22} {1e3 / t['wall_ms']:>9.2f} {t['wall_ms']:>9.2f} {t['cpu_ms']:>9.2f} {vs_ref:>13} "
            f"{bare['wall_ms'] / t['wall_ms']:>8.2f}x"
        )
    step, sampled = times["ours"], times["ours + sampling"]
    lines.append(
        f"  data loading: {times['data']['wall_ms']:.3f} ms/batch = {100 * times['data']['wall_ms'] / sampled['wall_ms']:.1f}% "
        f"of ours + sampling; bookkeeping (1 - bare/ours): {100 * (1 - bare['wall_ms'] / step['wall_ms']):.1f}% "
        f"(CPU time: {100 * (1 - bare['cpu_ms'] / step['cpu_ms']):.1f}%)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--steps", type=int, help="steps per method per round (default: 10 for BC-RNN-GMM, 60 for BC-GMM); "
        "few steps and many rounds compare the methods closer in time on a machine whose speed drifts"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--json", type=Path, help="also write the medians to this file")
    parser.add_argument("--out", type=Path, help="also write the output, with its provenance header, to this file")
    parser.add_argument("--no-compiled", action="store_true", help="leave out the compiled step (train.compile=true)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    with recorded(args.out, extra=f"{args.threads} threads, device {device}"):
        run(args, device)


def run(args: argparse.Namespace, device: torch.device) -> None:
    """Time every model's methods in alternating rounds; print (and with `--json` write) the medians."""
    from manipagents.data import load_lerobot
    from manipagents.trainers.cores import cpu_bf16_unsupported_reason

    tmp = Path(tempfile.mkdtemp(prefix="train_throughput_"))
    source = load_lerobot(write_dataset(tmp / "lift_synthetic"), cache_dir=tmp / "cache")
    try:
        import robomimic  # noqa: F401

        have_robomimic = True
    except ImportError:
        have_robomimic = False
        print("robomimic is not installed: comparing with the bare step only")

    print(f"dataset: {source.num_frames} frames")
    bf16 = device.type != "cpu" or cpu_bf16_unsupported_reason() is None
    if not bf16:
        print(f"bf16: unsupported on this CPU ({torch.backends.cpu.get_cpu_capability()})")
    results = {}
    for model in args.models:
        spec = MODELS[model]
        step, sampled_step, sample = ours(source, spec["preset"], device)
        methods: dict[str, Callable[[], None]] = {"ours": step, "ours + sampling": sampled_step}
        if not args.no_compiled:
            methods["compiled"] = ours(source, spec["preset"], device, "train.compile=true")[0]
        if spec["rnn"] and bf16:
            methods["ours (bf16 cores)"] = ours(source, spec["preset"], device, "train.precision=bf16")[0]
        if have_robomimic:
            methods["robomimic"] = robomimic_step(spec["rnn"], device)
        methods["bare"] = bare_step(spec["rnn"], device)
        methods["data"] = sample
        results[model] = measure(methods, args.steps or spec["steps"], args.rounds, device)
        print("\n".join(report(model, results[model])), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"threads": args.threads, "device": str(device), "torch": torch.__version__, "results": results}, indent=2))


if __name__ == "__main__":
    main()
