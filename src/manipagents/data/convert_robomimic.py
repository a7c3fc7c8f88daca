"""Convert a robomimic hdf5 dataset to a LeRobot v3.0 dataset.

robomimic's layout (robomimic paper, App. B): `data/demo_<i>/` holds `obs/<key>`,
`next_obs/<key>`, `actions`, `rewards`, `dones` and `states` (the simulator
state) per step, `data.attrs["env_args"]` the environment's JSON metadata and
`mask/<filter_key>` the names of the demos in each filter key (`train`, `valid`,
`better`, `20_percent`, ...). The result has:

* `observation.<key>` (float32) for low-dimensional observations and
  `observation.images.<key without "_image">` for image observations;
* `action` (float32), `next.reward` (float32), `next.done` (bool), `state`
  (float64, unchanged);
* the `train`/`valid` masks as the splits and every other mask as a filter key, the
  parsed `env_args` in the sidecar's `meta`.

`next_obs` is not stored: next observations are rebuilt from the following frame
(at an episode's last frame the frame's own observation is used instead of robomimic's
post-terminal `next_obs`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatasetError
from .writer import LeRobotWriter

__all__ = ["convert_robomimic"]

_DEFAULT_FPS = 20  # robosuite's default control frequency (robomimic paper, App. B)


def convert_robomimic(
    in_hdf5: str | Path,
    out_dir: str | Path,
    *,
    image_mode: str = "video",
    video_codec: str = "libx264",
    overwrite: bool = False,
) -> Path:
    """Convert the robomimic file `in_hdf5` into the LeRobot dataset `out_dir`.

    Returns `out_dir`. Raises `DatasetError` when the file does not follow
    robomimic's layout (naming the demo and key at fault).
    """
    import h5py

    in_hdf5 = Path(in_hdf5)
    if not in_hdf5.is_file():
        raise DatasetError(f"{in_hdf5}: file not found")
    with h5py.File(in_hdf5, "r") as f:
        if "data" not in f or not len(f["data"]):
            raise DatasetError(f"{in_hdf5}: no 'data' group with demos; expected robomimic's data/demo_<i> layout")
        data = f["data"]
        demos = sorted(data.keys(), key=_demo_number)
        env_args = _env_args(data, in_hdf5)
        columns = _columns(data[demos[0]], f"{in_hdf5}:data/{demos[0]}")
        features = {name: spec for name, (_, spec) in columns.items()}
        kwargs = env_args.get("env_kwargs", {})
        robots = kwargs.get("robots")
        writer = LeRobotWriter(
            out_dir,
            fps=int(kwargs.get("control_freq", _DEFAULT_FPS)),
            features=features,
            robot_type=robots[0] if isinstance(robots, list) and robots else robots,
            image_mode=image_mode,
            video_codec=video_codec,
            overwrite=overwrite,
        )
        task = str(env_args.get("env_name", in_hdf5.stem))
        with writer:
            for demo in demos:
                group = data[demo]
                frames = {}
                for name, (path, spec) in columns.items():
                    try:
                        values = group[path][()]
                    except KeyError:
                        raise DatasetError(
                            f"{in_hdf5}:data/{demo} has no {path!r} (data/{demos[0]} has it)"
                        ) from None
                    frames[name] = _as_feature(values, spec)
                writer.add_episode(frames, task=task, info={"demo": demo})
            masks = _masks(f, demos, in_hdf5)
            splits = None
            if {"train", "valid"} <= set(masks):
                splits = {"train": masks.pop("train"), "valid": masks.pop("valid")}
            meta = {"source": "robomimic", "source_file": in_hdf5.name, "env_args": env_args}
            return writer.finalize(splits=splits, filter_keys=masks, meta=meta)


def _demo_number(name: str) -> tuple[int, str]:
    match = re.search(r"(\d+)$", name)
    return (int(match.group(1)) if match else -1, name)


def _env_args(data: Any, path: Path) -> dict[str, Any]:
    raw = data.attrs.get("env_args")
    if raw is None:
        return {}
    try:
        return json.loads(raw)
    except (TypeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: data.attrs['env_args'] is not valid JSON: {err}") from None


def _columns(demo: Any, where: str) -> dict[str, tuple[str, dict[str, Any]]]:
    """`feature name -> (path inside a demo group, feature spec)` from one demo."""
    if "actions" not in demo or "obs" not in demo:
        raise DatasetError(f"{where}: a robomimic demo needs 'actions' and 'obs'")
    out: dict[str, tuple[str, dict[str, Any]]] = {}
    for key in sorted(demo["obs"].keys()):
        ds = demo["obs"][key]
        if ds.dtype == np.uint8 and ds.ndim == 4:
            name = f"observation.images.{key.removesuffix('_image')}"
            spec = {"dtype": "video", "shape": tuple(ds.shape[1:]), "names": ["height", "width", "channels"]}
        else:
            dtype = "float32" if ds.dtype.kind == "f" else str(ds.dtype)
            spec = {"dtype": dtype, "shape": tuple(ds.shape[1:]) or (1,), "names": None}
            name = f"observation.{key}"
        out[name] = (f"obs/{key}", spec)
    out["action"] = ("actions", {"dtype": "float32", "shape": tuple(demo["actions"].shape[1:]), "names": None})
    if "rewards" in demo:
        out["next.reward"] = ("rewards", {"dtype": "float32", "shape": (1,), "names": None})
    if "dones" in demo:
        out["next.done"] = ("dones", {"dtype": "bool", "shape": (1,), "names": None})
    if "states" in demo:
        out["state"] = ("states", {"dtype": "float64", "shape": tuple(demo["states"].shape[1:]), "names": None})
    return out


def _as_feature(values: np.ndarray, spec: dict[str, Any]) -> np.ndarray:
    if spec["dtype"] == "video":
        return values
    return values.reshape(len(values), *spec["shape"]).astype(spec["dtype"])


def _masks(f: Any, demos: list[str], path: Path) -> dict[str, list[int]]:
    if "mask" not in f:
        return {}
    position = {d: p for p, d in enumerate(demos)}
    out = {}
    for key in f["mask"].keys():
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in f["mask"][key][()]]
        unknown = [n for n in names if n not in position]
        if unknown:
            raise DatasetError(f"{path}: mask/{key} names demos {unknown[:5]} that are not in data/")
        out[key] = sorted(position[n] for n in names)
    return out
