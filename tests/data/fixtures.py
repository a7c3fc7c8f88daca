"""Small LeRobot datasets built on the fly, in every format the reader supports.

* :func:`write_lerobot_dataset` — lerobot's own writer (``LeRobotDataset.create``,
  ``add_frame``, ``save_episode``, ``finalize``), format v3.0;
* :func:`write_our_dataset` — :class:`manipagents.data.LeRobotWriter`, format v3.0;
* :func:`write_v2_dataset` — a v2.1 / v2.0 folder laid out by hand (one parquet and
  one mp4 per episode, ``episodes.jsonl``, ``tasks.jsonl``, ``episodes_stats.jsonl``);
* :func:`write_robomimic_hdf5` — a robomimic hdf5 file.

Every writer returns the episodes it wrote (``feature name -> array [T, ...]``) so tests
compare what is read against what was written. Images are smooth, slowly moving
gradients so that lossy video stays within a few grey levels of the original.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from manipagents.data.checksums import CHECKSUMS_PATH, write_checksums

STATE_DIM, ACTION_DIM = 3, 2
IMAGE_SHAPE = (32, 32, 3)
CAMERA = "observation.images.front"


def smooth_frames(length: int, shape: tuple[int, int, int] = IMAGE_SHAPE, *, seed: int = 0) -> np.ndarray:
    """``[length, H, W, C]`` uint8 low-frequency gradients that shift from frame to frame."""
    h, w, c = shape
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    t = np.arange(length)[:, None, None, None]
    ch = np.arange(c)[None, None, None, :]
    phase = 2 * np.pi * (x[None, ..., None] + 0.5 * y[None, ..., None] + 0.04 * t + 0.05 * ch + 0.17 * seed)
    return (128 + 90 * np.sin(phase) * (1 - 0.2 * ch)).round().astype(np.uint8)


def synthetic_episode(
    length: int, *, seed: int, camera: str | None = None, image_shape=IMAGE_SHAPE, state: bool = False
) -> dict[str, np.ndarray]:
    """One episode of low-dim observations, actions, rewards and dones (+ a camera)."""
    rng = np.random.default_rng(seed)
    ep = {
        "observation.state": rng.normal(size=(length, STATE_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(length, ACTION_DIM)).astype(np.float32),
        "next.reward": rng.uniform(size=(length, 1)).astype(np.float32),
        "next.done": (np.arange(length) == length - 1)[:, None],
    }
    if camera is not None:
        ep[camera] = smooth_frames(length, image_shape, seed=seed)
    if state:
        ep["state"] = rng.normal(size=(length, 5))
    return ep


def feature_specs(camera_dtype: str | None = None, image_shape=IMAGE_SHAPE, state: bool = False) -> dict:
    """LeRobot feature declarations matching :func:`synthetic_episode`."""
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if camera_dtype is not None:
        features[CAMERA] = {"dtype": camera_dtype, "shape": image_shape, "names": ["height", "width", "channels"]}
    if state:
        features["state"] = {"dtype": "float64", "shape": (5,), "names": None}
    return features


def task_of(episode: int) -> str:
    return f"task {episode % 2}"


def write_lerobot_dataset(
    root: Path,
    *,
    lengths: Sequence[int] = (6, 9, 7),
    camera_dtype: str | None = None,
    vcodec: str = "h264",
    fps: int = 10,
    seed: int = 0,
) -> list[dict[str, np.ndarray]]:
    """Write a v3.0 dataset with lerobot's ``LeRobotDataset`` writer."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        "test/fixture", fps, root=root, features=feature_specs(camera_dtype),
        use_videos=camera_dtype == "video", vcodec=vcodec,
    )
    episodes = []
    for e, length in enumerate(lengths):
        ep = synthetic_episode(length, seed=seed + e, camera=CAMERA if camera_dtype else None)
        for t in range(length):
            ds.add_frame({**{k: v[t] for k, v in ep.items()}, "task": task_of(e)})
        ds.save_episode()
        episodes.append(ep)
    ds.finalize()
    return episodes


def write_our_dataset(
    root: Path,
    *,
    lengths: Sequence[int] = (6, 9, 7),
    image_mode: str | None = None,
    fps: int = 10,
    seed: int = 0,
    state: bool = False,
    checksums: bool = True,
    **writer_kwargs,
) -> list[dict[str, np.ndarray]]:
    """Write a v3.0 dataset with :class:`~manipagents.data.LeRobotWriter` (without its
    `meta/checksums.json` when `checksums` is False, as other writers leave it out)."""
    from manipagents.data.writer import LeRobotWriter

    finalize = {k: writer_kwargs.pop(k) for k in ("splits", "filter_keys", "meta") if k in writer_kwargs}
    writer = LeRobotWriter(
        root, fps=fps, features=feature_specs(image_mode, state=state),
        image_mode=image_mode or "video", **writer_kwargs,
    )
    episodes = []
    for e, length in enumerate(lengths):
        ep = synthetic_episode(length, seed=seed + e, camera=CAMERA if image_mode else None, state=state)
        writer.add_episode(ep, task=task_of(e), info={"length": length})
        episodes.append(ep)
    writer.finalize(**finalize)
    if not checksums:
        (Path(root) / CHECKSUMS_PATH).unlink()
    return episodes


def write_v2_dataset(
    root: Path,
    *,
    lengths: Sequence[int] = (6, 9, 7),
    version: str = "v2.1",
    video: bool = False,
    fps: int = 10,
    seed: int = 0,
    video_fps: int | None = None,
    checksums: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Lay out a v2.1 (or v2.0) dataset by hand, one parquet (and mp4) per episode.

    Vectors are stored as variable-length lists (as ``datasets`` < 4 wrote them). With
    ``video_fps`` set to a multiple of ``fps``, each mp4 holds extra frames between the
    episode's frames (a negated image), so only timestamp lookup finds the right ones.
    With `checksums`, the digests of the files are recorded by `write_checksums`.
    """
    from manipagents.data.video import VideoEncoder

    root = Path(root)
    (root / "meta").mkdir(parents=True)
    features = feature_specs("video" if video else None)
    features.update({
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    })
    episodes, offset, stats_lines = [], 0, []
    for e, length in enumerate(lengths):
        ep = synthetic_episode(length, seed=seed + e, camera=CAMERA if video else None)
        t = np.arange(length)
        columns = {
            "observation.state": pa.array(ep["observation.state"].tolist(), pa.list_(pa.float32())),
            "action": pa.array(ep["action"].tolist(), pa.list_(pa.float32())),
            "next.reward": pa.array(ep["next.reward"][:, 0]),
            "next.done": pa.array(ep["next.done"][:, 0]),
            "timestamp": pa.array((t / fps).astype(np.float32)),
            "frame_index": pa.array(t.astype(np.int64)),
            "episode_index": pa.array(np.full(length, e, np.int64)),
            "index": pa.array(np.arange(offset, offset + length, dtype=np.int64)),
            "task_index": pa.array(np.full(length, e % 2, np.int64)),
        }
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        if video:
            step = (video_fps or fps) // fps
            frames = ep[CAMERA]
            if step > 1:
                filler = 255 - frames
                frames = np.stack([frames] + [filler] * (step - 1), axis=1).reshape(-1, *frames.shape[1:])
            vpath = root / f"videos/chunk-000/{CAMERA}/episode_{e:06d}.mp4"
            enc = VideoEncoder(vpath, fps=fps * step, height=IMAGE_SHAPE[0], width=IMAGE_SHAPE[1],
                               options={"crf": "18"})
            enc.encode(frames)
            enc.close()
        stats_lines.append({"episode_index": e, "stats": _numpy_stats(ep)})
        episodes.append(ep)
        offset += length
    info = {
        "codebase_version": version,
        "robot_type": "test_bot",
        "total_episodes": len(lengths),
        "total_frames": offset,
        "total_tasks": 2,
        "total_videos": len(lengths) if video else 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4" if video else None,
        "features": {k: {**v, "shape": list(v["shape"])} for k, v in features.items()},
    }
    _write_json(root / "meta/info.json", info)
    _write_jsonl(root / "meta/episodes.jsonl",
                 [{"episode_index": e, "tasks": [task_of(e)], "length": n} for e, n in enumerate(lengths)])
    _write_jsonl(root / "meta/tasks.jsonl", [{"task_index": i, "task": f"task {i}"} for i in range(2)])
    if version == "v2.1":
        _write_jsonl(root / "meta/episodes_stats.jsonl", stats_lines)
    else:
        everything = {k: np.concatenate([ep[k] for ep in episodes]) for k in episodes[0] if k != CAMERA}
        _write_json(root / "meta/stats.json", _numpy_stats(everything))
    if checksums:
        write_checksums(root)
    return episodes


def _numpy_stats(ep: dict[str, np.ndarray]) -> dict:
    out = {}
    for k, v in ep.items():
        if k == CAMERA:
            x = v.reshape(-1, v.shape[-1]) / 255.0
            shape = (v.shape[-1], 1, 1)
        else:
            x = v.reshape(len(v), -1).astype(np.float64)
            shape = v.shape[1:]
        out[k] = {s: getattr(np, s)(x, axis=0).reshape(shape).tolist() for s in ("min", "max", "mean", "std")}
        out[k]["count"] = [len(v)]
    return out


def write_robomimic_hdf5(
    path: Path, *, lengths: Sequence[int] = (5, 7, 6, 4), image: bool = True, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """A robomimic-style hdf5 file (``data/demo_<i>``, ``mask/<key>``, ``env_args``)."""
    import h5py

    rng = np.random.default_rng(seed)
    demos = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20, "robots": ["Panda"]}}
        data.attrs["env_args"] = json.dumps(env_args)
        total = 0
        for i, n in enumerate(lengths):
            demo = {
                "obs/robot0_eef_pos": rng.normal(size=(n, 3)),
                "obs/object": rng.normal(size=(n, 10)),
                "actions": rng.uniform(-1, 1, size=(n, 7)),
                "rewards": (np.arange(n) == n - 1).astype(np.float64),
                "dones": (np.arange(n) == n - 1).astype(np.int64),
                "states": rng.normal(size=(n, 9)),
            }
            if image:
                demo["obs/agentview_image"] = smooth_frames(n, (16, 16, 3), seed=i)
            demo["next_obs/robot0_eef_pos"] = np.roll(demo["obs/robot0_eef_pos"], -1, axis=0)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = n
            for key, value in demo.items():
                g.create_dataset(key, data=value)
            demos.append(demo)
            total += n
        data.attrs["total"] = total
        names = [f"demo_{i}" for i in range(len(lengths))]
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array(names[1:], dtype="S"))
        mask.create_dataset("valid", data=np.array(names[:1], dtype="S"))
        mask.create_dataset("better", data=np.array(names[::2], dtype="S"))
    return demos


# --------------------------------------------------------------------- mutations


def rewrite_parquet(path: Path, transform: Callable[[pa.Table], pa.Table]) -> None:
    """Replace the parquet file ``path`` by ``transform(table)``."""
    table = pq.read_table(path)
    pq.write_table(transform(table), path)


def edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    data = json.loads(Path(path).read_text())
    edit(data)
    _write_json(Path(path), data)


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))


def _write_jsonl(path: Path, items) -> None:
    path.write_text("".join(json.dumps(i) + "\n" for i in items))


def touch_later(path: Path) -> None:
    """Move the modification time of ``path`` forward (content-key changes)."""
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
