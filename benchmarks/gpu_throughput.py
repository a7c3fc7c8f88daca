"""GPU training throughput: our eager and compiled steps vs robomimic 0.3.0 on one CUDA GPU.

Three robomimic models with the shapes of their tables (Lift: 19-D low-dim observation in
four entries, or proprioception plus two 84x84 cameras; 7-D actions):

* BC-RNN-GMM low-dim (Table 8): 2x400 LSTM, 5-mode GMM, batch 100 x 10;
* BC-RNN-GMM image (Table 9): ResNet-18 + spatial softmax per camera, crop 76,
  2x1000 LSTM, batch 16 x 10;
* BCQ low-dim (Table 10, PH): VAE sampler, two 300x400 critics, batch 100.

For each model, in alternating rounds on the same GPU:

* ours, eager: `OfflineTrainer.optimize(batch)` on batches drawn from a replay buffer
  whose storage lives on the GPU (the dataset is created there, so `buffer.sample()`
  gathers on the device); the step itself makes no host synchronisation, which the
  script checks with `torch.cuda.set_sync_debug_mode` on one step (BC-RNN makes one:
  the recurrent core asks whether a window holds an episode start);
* ours, compiled: the same with `train.compile=true` and `train.compile_mode`
  (`--compile-mode`, default `reduce-overhead`: CUDA graphs); its compile time is printed;
* robomimic 0.3.0 (when importable): `algo.train_on_batch(algo.process_batch_for_training(batch))`,
  its models on the same GPU.

GPU utilisation is sampled while each method runs (`torch.cuda.utilization()`, which needs
`pynvml`, else `nvidia-smi`; "n/a" without either). The batches of a round are sampled
before it, so the timings are the steps alone; `buffer.sample()` is timed on its own.

Without a CUDA device the script says "no CUDA device: CPU fallback" and runs the eager
step and robomimic for a few steps on the CPU with small batches (a check that it runs,
not a measurement; the compiled step is left out there, as inductor's C++ compilation
takes minutes per model on a small CPU).

Run: `python benchmarks/gpu_throughput.py [--rounds 5] [--steps 20] [--models bc_rnn bc_rnn_image bcq]
[--out benchmarks/results/gpu_throughput-DATE.txt]`.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from algorithm_throughput import (  # noqa: E402
    ACTION_DIM,
    CAMERAS,
    IMAGE_SIZE,
    LOW_DIM,
    PROPRIO,
    robomimic_image_step,
    robomimic_step,
)
from provenance import recorded  # noqa: E402

MODELS = {
    # name: (preset, observation, batch size on a GPU, on the CPU fallback)
    "bc_rnn": ("bc_rnn/low_dim/ph", "low_dim", 100, 8),
    "bc_rnn_image": ("bc_rnn/image/ph", "image", 16, 2),
    "bcq": ("bcq/low_dim/ph", "low_dim", 100, 16),
}


class DeviceSource:
    """A synthetic Lift-shaped dataset created on `device`: what `make_replay_buffer` reads
    from a `LeRobotSource` (episode bounds, splits, the data as one TensorDict)."""

    def __init__(self, obs_mode: str, device: torch.device, num_episodes: int = 20, length: int = 50) -> None:
        n = num_episodes * length
        self.root = "synthetic"
        self.num_episodes, self.num_frames = num_episodes, n
        self.episode_lengths = torch.full((num_episodes,), length)
        self.episode_starts = torch.arange(num_episodes) * length
        frame = torch.arange(n) % length
        last = frame == length - 1
        self.next_index = torch.where(last, torch.arange(n), torch.arange(n) + 1)
        low_dim = PROPRIO if obs_mode == "image" else LOW_DIM
        obs = {k: torch.randn(n, d, device=device) for k, d in low_dim.items()}
        if obs_mode == "image":
            obs["images"] = {
                c: torch.randint(0, 256, (n, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=torch.uint8, device=device) for c in CAMERAS
            }
        flags = last.unsqueeze(-1).to(device)
        self._td = TensorDict(
            {
                "observation": obs,
                "action": torch.rand(n, ACTION_DIM, device=device) * 2 - 1,
                "episode": (torch.arange(n) // length).to(device),
                "frame_index": frame.to(device),
                "is_init": (frame == 0).unsqueeze(-1).to(device),
                "next": {"reward": flags.float(), "done": flags, "terminated": flags},
            },
            batch_size=[n],
            device=device,
        )
        self.splits = {"train": list(range(num_episodes))}
        self.filter_keys: dict = {}
        self.meta: dict = {}

    def as_tensordict(self) -> TensorDict:
        return self._td


def ours(model: str, batch_size: int, device: torch.device, *overrides: str):
    """(our trainer, its replay buffer) for `model`, networks and replay storage on `device`."""
    from manipagents.data.replay import make_replay_buffer
    from manipagents.trainers import OfflineTrainer, apply_overrides, get_preset
    from manipagents.trainers.offline import build_parts, data_spec, observation_keys

    preset, obs_mode, _, _ = MODELS[model]
    source = DeviceSource(obs_mode, device)
    config = apply_overrides(get_preset(preset), [f"train.batch_size={batch_size}", f"device={device.type}", *overrides])
    if obs_mode == "image":
        keys = [f"observation.{k}" for k in PROPRIO] + [f"observation.images.{c}" for c in CAMERAS]
        config = apply_overrides(config, [f"observation.keys={','.join(keys)}"])
    spec = data_spec(source, observation_keys(config, source))
    torch.manual_seed(0)
    parts = build_parts(config, spec, source, device)
    buffer = make_replay_buffer(
        source, parts.sample_kind, batch_size=batch_size, keys=parts.sample_keys(source), seed=0, **parts.sampler_kwargs
    )
    parts.loss.train()
    return OfflineTrainer(config, parts, spec, train_buffer=buffer, device=device), buffer


def robomimic_method(model: str, batch_size: int, device: torch.device) -> Callable[[], object]:
    if model == "bc_rnn_image":
        return robomimic_image_step(batch_size, 10, str(device))
    if model == "bcq":
        return robomimic_step("bcq", "ph", batch_size, 1, str(device))
    import train_throughput

    return train_throughput.robomimic_step(True, device, batch_size=batch_size)


class UtilisationSampler:
    """Samples the GPU's utilisation (percent) in a background thread while it is entered."""

    def __init__(self, device: torch.device) -> None:
        self.read = _utilisation_reader(device)
        self.samples: list[float] = []

    def __enter__(self) -> UtilisationSampler:
        self.samples, self._stop = [], threading.Event()
        if self.read is not None:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            value = self.read()
            if value is not None:
                self.samples.append(value)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self.read is not None:
            self._thread.join()


def _utilisation_reader(device: torch.device) -> Callable[[], float | None] | None:
    if device.type != "cuda":
        return None
    try:
        torch.cuda.utilization(device)
        return lambda: float(torch.cuda.utilization(device))
    except Exception:  # no pynvml
        pass
    if shutil.which("nvidia-smi") is None:
        return None
    index = device.index if device.index is not None else torch.cuda.current_device()

    def read() -> float | None:
        result = subprocess.run(
            ["nvidia-smi", f"--id={index}", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits"],
            capture_output=True, text=True,
        )
        return float(result.stdout.strip()) if result.returncode == 0 and result.stdout.strip() else None

    return read


def host_syncs(step: Callable[[], object], device: torch.device) -> str:
    """How many host synchronisations one call of `step` makes (CUDA only)."""
    if device.type != "cuda":
        return "n/a"
    torch.cuda.synchronize(device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return str(sum("synchroniz" in str(w.message) for w in caught))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20, help="steps per method per round")
    parser.add_argument("--compile-mode", default="reduce-overhead", help="train.compile_mode of the compiled step")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the CPU fallback)")
    parser.add_argument("--out", type=Path, help="also write the output, with its provenance header, to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cuda = torch.cuda.is_available()
    with recorded(args.out, extra=f"{args.threads} threads" + (f", CUDA {torch.version.cuda}" if cuda else "")):
        run(args, torch.device("cuda" if cuda else "cpu"))


def run(args: argparse.Namespace, device: torch.device) -> None:
    """Time every model's methods in alternating rounds on `device` (a few small steps on the CPU fallback)."""
    cuda = device.type == "cuda"
    if cuda:
        print(f"device: {torch.cuda.get_device_name(device)}")
    else:
        print("no CUDA device: CPU fallback (small batches, a few steps: a check that the script runs, not a measurement)")
        args.rounds, args.steps = min(args.rounds, 2), min(args.steps, 2)
    try:
        import robomimic  # noqa: F401

        have_robomimic = True
    except ImportError:
        have_robomimic = False
        print("robomimic is not installed: ours only (pip install robomimic==0.3.0 six)")
    sync = (lambda: torch.cuda.synchronize(device)) if cuda else (lambda: None)

    for model in args.models:
        batch_size = MODELS[model][2] if cuda else MODELS[model][3]
        eager, buffer = ours(model, batch_size, device)
        batches = [buffer.sample() for _ in range(args.steps)]
        methods: dict[str, Callable[[int], object]] = {"ours, eager": lambda i: eager.optimize(batches[i])}
        compiled = None
        if cuda:
            compiled, _ = ours(model, batch_size, device, "train.compile=true", f"train.compile_mode={args.compile_mode}")
            methods[f"ours, compiled ({args.compile_mode})"] = lambda i: compiled.optimize(batches[i])
        if have_robomimic:
            step = robomimic_method(model, batch_size, device)
            methods["robomimic 0.3.0"] = lambda i, step=step: step()
        for method in methods.values():  # warm-up: the compiled step compiles (and records its graphs) here
            for i in range(3 if cuda else 2):
                method(i % len(batches))
        sync()
        syncs = host_syncs(lambda: eager.optimize(batches[0]), device)
        times: dict[str, list[float]] = {name: [] for name in methods}
        utilisation: dict[str, list[float]] = {name: [] for name in methods}
        sample_ms = []
        for _ in range(args.rounds):
            start = time.perf_counter()
            batches = [buffer.sample() for _ in range(args.steps)]
            sync()
            sample_ms.append(1e3 * (time.perf_counter() - start) / args.steps)
            for name, method in methods.items():
                with UtilisationSampler(device) as sampler:
                    sync()
                    start = time.perf_counter()
                    for i in range(args.steps):
                        method(i)
                    sync()
                    times[name].append(1e3 * (time.perf_counter() - start) / args.steps)
                utilisation[name] += sampler.samples
        shape = f"{batch_size} x 10" if model.startswith("bc_rnn") else f"{batch_size} transitions"
        print(f"\n{model} ({MODELS[model][0]}, batch {shape}, median of {args.rounds} rounds x {args.steps} steps, {device})")
        compile_time = f"{compiled.compile_seconds:.1f} s" if compiled is not None else "n/a (no compiled step on the CPU fallback)"
        print(f"  compile time: {compile_time}; host syncs in one eager step: {syncs}; "
              f"buffer.sample(): {statistics.median(sample_ms):.2f} ms")
        medians = {name: statistics.median(values) for name, values in times.items()}
        reference = medians.get("robomimic 0.3.0")
        for name, ms in medians.items():
            util = f"{statistics.mean(utilisation[name]):5.1f}%" if utilisation[name] else "  n/a"
            ratio = f"{reference / ms:.2f}x" if reference else "n/a"
            print(f"  {name:<32} {ms:9.2f} ms/step {1e3 / ms:9.2f} steps/s  vs robomimic {ratio:>6}  GPU utilisation {util}")


if __name__ == "__main__":
    main()
