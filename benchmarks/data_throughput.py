"""Sequence-sampling throughput: our replay buffer vs LeRobotDataset vs robomimic.

One synthetic Lift-shaped dataset (robomimic's low-dim keys, 7-D actions) is written as
a robomimic hdf5 file, converted to LeRobot v3.0 by ``manipagents convert robomimic``
(timed: conversion frames/s), then sampled in windows of 10 steps, batches of 100, by

* ours: ``make_replay_buffer(source, kind, batch_size=100, seq_len=10).sample()``,
  once with the entries robomimic returns (observations, actions, rewards, dones:
  ``keys=``) and once with every entry of the dataset (next observations, timestamps,
  indices, ...), and the step / transition / subgoal kinds;
* LeRobot 0.4.x: ``LeRobotDataset`` with 10-step ``delta_timestamps`` + ``DataLoader``
  (0 and 2 workers);
* robomimic 0.3.0: ``SequenceDataset`` with ``hdf5_cache_mode="all"`` + ``DataLoader``.

An image variant (two 84x84 cameras stored as video, batch 16) compares ours with
LeRobotDataset. Each method is timed in alternating rounds; the medians and ratios are
printed. Run with ``python benchmarks/data_throughput.py [--episodes 200] [--rounds 5]
[--out benchmarks/results/data_throughput-DATE.txt]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import recorded  # noqa: E402

LOW_DIM = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "object": 10}
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")


def write_robomimic_hdf5(path: Path, episodes: int, length: int, images: bool, seed: int = 0) -> int:
    """A robomimic-layout hdf5 file of smooth random trajectories; returns the frame count."""
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for i in range(episodes):
            n = int(length + rng.integers(-length // 5, length // 5 + 1))
            demo = data.create_group(f"demo_{i}")
            obs = {k: np.cumsum(rng.normal(0, 0.01, (n + 1, d)), 0).astype(np.float32) for k, d in LOW_DIM.items()}
            if images:
                for cam in CAMERAS:
                    obs[cam] = rng.integers(0, 255, (n + 1, 84, 84, 3), dtype=np.uint8)
            for k, v in obs.items():
                demo.create_dataset(f"obs/{k}", data=v[:-1])
                demo.create_dataset(f"next_obs/{k}", data=v[1:])
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)).astype(np.float32))
            rewards = np.zeros(n, dtype=np.float32)
            rewards[-1] = 1.0
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=(rewards > 0).astype(np.int64))
            demo.create_dataset("states", data=rng.normal(size=(n, 32)))
            demo.attrs["num_samples"] = n
            total += n
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        names = np.array([f"demo_{i}".encode() for i in range(episodes)])
        f.create_dataset("mask/train", data=names[: int(0.9 * episodes)])
        f.create_dataset("mask/valid", data=names[int(0.9 * episodes) :])
    return total


def rate(fn: Callable[[], object], samples_per_call: int, seconds: float) -> float:
    """Samples per second of ``fn`` over about ``seconds`` (after one warm-up call)."""
    fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return calls * samples_per_call / (time.perf_counter() - start)


def loader_iter(dataset, batch_size: int, workers: int) -> Callable[[], object]:
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, num_workers=workers, drop_last=True,
        persistent_workers=workers > 0,
    )
    state = {"it": iter(loader)}

    def next_batch():
        try:
            return next(state["it"])
        except StopIteration:
            state["it"] = iter(loader)
            return next(state["it"])

    return next_batch


def lerobot_dataset(root: Path, keys: list[str], seq_len: int, fps: int):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    deltas = {k: [i / fps for i in range(seq_len)] for k in keys}
    return LeRobotDataset("local/bench", root=root, delta_timestamps=deltas, video_backend="pyav")


def robomimic_dataset(path: Path, seq_len: int, images: bool):
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    obs_keys = list(LOW_DIM) + (list(CAMERAS) if images else [])
    ObsUtils.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": list(LOW_DIM), "rgb": list(CAMERAS) if images else []}}
    )
    return SequenceDataset(
        hdf5_path=str(path), obs_keys=obs_keys, dataset_keys=("actions", "rewards", "dones"),
        load_next_obs=False, frame_stack=1, seq_length=seq_len, pad_frame_stack=True,
        pad_seq_length=True, get_pad_mask=True, goal_mode=None,
        hdf5_cache_mode="all" if not images else "low_dim", hdf5_use_swmr=True,
        hdf5_normalize_obs=False, filter_by_attribute=None,
    )


def median_table(results: dict[str, list[float]]) -> dict[str, float]:
    return {k: statistics.median(v) for k, v in results.items()}


def run(args: argparse.Namespace) -> None:
    from manipagents.data import convert_robomimic, load_lerobot, make_replay_buffer

    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="manipagents-bench-"))
    os.environ.setdefault("MANIPAGENTS_CACHE", str(work / "cache"))

    for images in (False, True):
        label = "image (2 x 84x84 video)" if images else "low-dim"
        episodes = args.episodes if not images else max(args.episodes // 10, 10)
        batch = 100 if not images else 16
        h5 = work / f"demo_{'im' if images else 'ld'}.hdf5"
        frames = write_robomimic_hdf5(h5, episodes, 150, images)
        out = work / f"lerobot_{'im' if images else 'ld'}"
        t0 = time.perf_counter()
        convert_robomimic(h5, out)
        convert_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        source = load_lerobot(out)
        source.as_tensordict()
        open_s = time.perf_counter() - t0
        print(f"\n== {label}: {episodes} episodes, {frames} frames")
        print(f"convert robomimic -> LeRobot: {frames / convert_s:,.0f} frames/s; "
              f"first open (decode + memmap): {frames / open_s:,.0f} frames/s")

        keys = [f"observation.{k}" for k in LOW_DIM] + ["action"]
        if images:
            keys += [f"observation.images.{c.removesuffix('_image')}" for c in CAMERAS]
        methods: dict[str, Callable[[], object]] = {}
        kinds = ("sequence", "step", "transition", "subgoal") if not images else ("sequence",)
        # what robomimic's SequenceDataset returns here: observations, actions, rewards, dones
        same_keys = [("observation", *k.split(".")[1:]) for k in keys if k != "action"] + [
            "action", ("next", "reward"), ("next", "done")]
        methods["ours[sequence, same keys]"] = make_replay_buffer(
            source, "sequence", batch_size=batch, seq_len=10, keys=same_keys).sample
        for kind in kinds:
            rb = make_replay_buffer(source, kind, batch_size=batch, seq_len=10)
            methods[f"ours[{kind}, all keys]"] = rb.sample
        lerobot = lerobot_dataset(out, keys, 10, source.fps)
        methods["lerobot[0 workers]"] = loader_iter(lerobot, batch, 0)
        if args.workers:
            methods[f"lerobot[{args.workers} workers]"] = loader_iter(lerobot, batch, args.workers)
        if not images:
            methods["robomimic[cache all]"] = loader_iter(robomimic_dataset(h5, 10, images), batch, 0)

        results: dict[str, list[float]] = {k: [] for k in methods}
        for _ in range(args.rounds):
            for name, fn in methods.items():
                seconds = args.seconds if not name.startswith("lerobot") else args.seconds * 2
                results[name].append(rate(fn, batch, seconds))
        med = median_table(results)
        print(f"{'method':<24}{'samples/s (median)':>20}{'vs lerobot[0]':>16}{'vs robomimic':>14}")
        for name, value in med.items():
            vs_lr = value / med["lerobot[0 workers]"]
            vs_rm = value / med["robomimic[cache all]"] if "robomimic[cache all]" in med else float("nan")
            print(f"{name:<24}{value:>20,.0f}{vs_lr:>15.1f}x{vs_rm:>13.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=1.0, help="time per method per round")
    parser.add_argument("--workers", type=int, default=2, help="extra LeRobot DataLoader worker count")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, help="also write the output, with its provenance header, to this file")
    args = parser.parse_args()
    with recorded(args.out, extra=f"{args.threads} threads"):
        run(args)


if __name__ == "__main__":
    main()
