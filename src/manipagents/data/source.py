"""Open a local LeRobot dataset (v3.0, v2.1, v2.0) as memory-mapped TensorDict storage.

>>> import pathlib, tempfile
>>> import numpy as np
>>> from manipagents.data import LeRobotWriter
>>> tmp = pathlib.Path(tempfile.mkdtemp())
>>> w = LeRobotWriter(tmp / "demo", fps=10, features={
...     "observation.state": {"dtype": "float32", "shape": (2,)},
...     "action": {"dtype": "float32", "shape": (1,)}})
>>> w.add_episode({"observation.state": np.zeros((4, 2), np.float32),
...                "action": np.ones((4, 1), np.float32)}, task="reach")
>>> src = load_lerobot(w.finalize(), cache_dir=tmp / "cache")
>>> td = src.as_tensordict()  # [num_frames], memory-mapped
>>> td.batch_size, td["next", "done"].squeeze(-1).tolist()
(torch.Size([4]), [False, False, False, True])
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase

from .cache import build_cache, build_dropped, entry_name, fingerprint, load_cache, read_manifest, resolve_cache_dir
from .checksums import verify_checksums
from .errors import DatasetError
from .format import FeatureSpec, parse_feature, read_info, stats_from_json
from .sidecar import parse_info_splits, read_sidecar
from .splits import make_splits

__all__ = ["LeRobotSource", "load_lerobot"]

log = logging.getLogger(__name__)


class LeRobotSource:
    """A converted dataset: metadata plus its frames as one memory-mapped TensorDict.

    Build it with `load_lerobot`. Episode positions `0..num_episodes-1` follow
    the storage order; `episode_ids[i]` is the dataset's `episode_index` of
    position `i`.

    Attributes:
        root, codebase_version, fps, robot_type, num_episodes, num_frames: as named.
        features: `name -> FeatureSpec` (visual shapes are `(H, W, C)`).
        tasks: `task_index -> task`.
        stats: `feature name -> {"mean", "std", "min", "max", "count", ...}` arrays, from
            `meta/stats.json` (or the aggregated `episodes_stats.jsonl` of v2.1).
        episode_starts / episode_lengths: first row and number of frames per episode.
        episode_ids: `episode_index` per position.
        splits / filter_keys: named lists of episode positions.
        episode_info: one dict of extras per episode (`{}` for foreign datasets).
        meta: dataset-level extras from the sidecar (`{}` for foreign datasets, apart from
            `split_seed` when the split had to be computed).
        next_index: `[num_frames]` row of each frame's successor in its episode (the
            frame itself at the last frame), for building next image observations.
        dropped_episodes: `episode_index` of episodes left out by `on_invalid="drop"`.
        cache_path: the folder holding the converted storage.
    """

    def __init__(
        self,
        root: Path,
        manifest: dict[str, Any],
        data: TensorDictBase,
        next_index: torch.Tensor,
        cache_path: Path,
        info_splits: Any,
    ) -> None:
        self.root = root
        self.cache_path = cache_path
        self.codebase_version: str = manifest["codebase_version"]
        self.fps: int = int(manifest["fps"])
        self.robot_type: str | None = manifest["robot_type"]
        self.features: dict[str, FeatureSpec] = {
            n: parse_feature(n, f, str(cache_path)) for n, f in manifest["features"].items()
        }
        self.tasks: dict[int, str] = {int(k): v for k, v in manifest["tasks"].items()}
        self.stats = stats_from_json(manifest["stats"], str(cache_path))
        self.episode_ids: list[int] = list(manifest["episode_ids"])
        self.episode_lengths = torch.tensor(manifest["episode_lengths"], dtype=torch.long)
        self.episode_starts = torch.cumsum(self.episode_lengths, 0) - self.episode_lengths
        self.num_episodes = len(self.episode_ids)
        self.num_frames = int(manifest["num_frames"])
        self.next_index = next_index
        self._data = data
        kept = manifest.get("kept_positions")
        all_ids = manifest.get("all_episode_ids", self.episode_ids)
        self.dropped_episodes = sorted(set(all_ids) - set(self.episode_ids))
        self._set_groups(read_sidecar(root, len(all_ids)), info_splits, kept)

    def _set_groups(self, sidecar: dict | None, info_splits: Any, kept: list[int] | None) -> None:
        remap = {old: new for new, old in enumerate(kept)} if kept is not None else None

        def positions(members: list[int]) -> list[int]:
            return members if remap is None else [remap[m] for m in members if m in remap]

        if sidecar is not None:
            self.filter_keys = {k: positions(v) for k, v in sidecar["filter_keys"].items()}
            self.episode_info = (
                sidecar["episode_info"] if kept is None else [sidecar["episode_info"][p] for p in kept]
            )
            self.meta = dict(sidecar["meta"])
            splits = {k: positions(v) for k, v in sidecar["splits"].items()} or None
        else:
            self.filter_keys, self.episode_info, self.meta = {}, [{} for _ in self.episode_ids], {}
            splits = parse_info_splits(info_splits, self.episode_ids, str(self.root / "meta/info.json"))
        if splits is None:
            seed = int(self.meta.get("split_seed", 0))
            splits = make_splits(self.num_episodes, None, seed=seed)
            self.meta["split_seed"] = seed
        self.splits: dict[str, list[int]] = splits

    def as_tensordict(self) -> TensorDictBase:
        """The whole dataset as a flat `[num_frames]` memory-mapped TensorDict.

        Treat it as read-only: writing to it writes to the cache on disk.
        """
        return self._data

    def episode(self, i: int) -> TensorDictBase:
        """The rows of the episode at position `i`."""
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode position {i} out of range for {self.num_episodes} episodes")
        start, length = int(self.episode_starts[i]), int(self.episode_lengths[i])
        return self._data[start:start + length]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.root)!r}, version={self.codebase_version}, "
            f"fps={self.fps}, episodes={self.num_episodes}, frames={self.num_frames})"
        )


def load_lerobot(
    root: str | Path,
    *,
    cache_dir: str | Path | None = None,
    on_invalid: Literal["error", "drop"] = "error",
    video_backend: str = "pyav",
    rebuild: bool = False,
    tolerance_s: float = 1e-4,
) -> LeRobotSource:
    """Open the LeRobot dataset folder `root` (format v3.0, v2.1 or v2.0).

    The first open converts the dataset into memory-mapped storage under `cache_dir`
    (default `$MANIPAGENTS_CACHE`, else the user cache dir); later opens of the same
    content map it without decoding anything.

    Args:
        root: the dataset folder (`meta/info.json`, `data/`, ...). Never downloads.
        cache_dir: where converted datasets are kept.
        on_invalid: what to do with episodes holding NaN or inf in an action or
            observation: `"error"` raises `DatasetError` naming them, `"drop"`
            leaves them out and logs which (positions then count the kept episodes).
        video_backend: `"pyav"` (the only backend).
        rebuild: convert again even when a cached conversion exists.
        tolerance_s: how far (s) a video frame's time may be from a row's timestamp.

    Raises:
        DatasetError: the dataset is missing, malformed or disagrees with its metadata.
    """
    if on_invalid not in ("error", "drop"):
        raise ValueError(f"on_invalid must be 'error' or 'drop', got {on_invalid!r}")
    if video_backend != "pyav":
        raise ValueError(f"video_backend must be 'pyav', got {video_backend!r}")
    root = Path(root).expanduser()
    info = read_info(root)
    entry = resolve_cache_dir(cache_dir) / entry_name(root, fingerprint(root))
    manifest = None if rebuild else read_manifest(entry)
    if manifest is None:
        verify_checksums(root)
        if info.codebase_version == "v3.0":
            from .reader_v3 import read_layout_v3 as read_layout
        else:
            from .reader_v2 import read_layout_v2 as read_layout
        build_cache(read_layout(info), entry, tolerance_s=tolerance_s, rebuild=rebuild)
        manifest = read_manifest(entry)
        if manifest is None:
            raise DatasetError(f"{entry}: conversion of {root} left no readable manifest")
    invalid = {int(p): reason for p, reason in manifest["invalid"].items()}
    if invalid:
        ids = manifest["episode_ids"]
        listing = "; ".join(f"episode {ids[p]}: {invalid[p]}" for p in sorted(invalid)[:10])
        if on_invalid == "error":
            raise DatasetError(
                f"{root}: {len(invalid)} episode(s) hold NaN or inf values ({listing}); pass "
                "on_invalid='drop' to leave them out"
            )
        log.warning("%s: dropping %d episode(s) with NaN or inf values: %s", root, len(invalid), listing)
        entry = build_dropped(entry, manifest, sorted(invalid))
        manifest = read_manifest(entry)
    data, next_index = load_cache(entry, int(manifest["num_frames"]))
    return LeRobotSource(root, manifest, data, next_index, entry, info.raw.get("splits"))
