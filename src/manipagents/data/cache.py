"""Conversion of a dataset into memory-mapped TensorDict storage, cached by content.

The first open of a dataset streams its parquet files (row group by row group) and
decodes its images and videos once into preallocated memory-mapped tensors, so a
dataset larger than RAM converts and opens. The result lives under
`<cache_dir>/<name>-<fingerprint>/`; the fingerprint hashes the metadata files and
the names, sizes and modification times of the data and video files, so a second open
maps the storage without decoding anything and a changed dataset is converted again.
Conversion writes to a temporary folder renamed into place at the end (atomic).

Storage layout (all `[N]` rows, N = number of frames):

* every non-string feature at its nested key (`observation.images.front` →
  `("observation", "images", "front")`, uint8 HWC), `episode_index` as `"episode"`;
* `("next", "reward")` float32 `[N, 1]`, `("next", "terminated" | "truncated" |
  "done")` bool `[N, 1]` (`done` is always set at an episode's last frame),
  `("next", "success")` when the data has it, `"is_init"` bool `[N, 1]`;
* `("next", "observation", ...)` for the low-dimensional observations: the following
  frame of the same episode, the frame itself at the episode's last frame. Image
  observations are not duplicated: `next_index` (stored next to the data) gives the
  row of the next frame.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from .boundary import reading
from .checksums import dataset_files
from .errors import DatasetError
from .format import DatasetLayout, stats_to_json
from .keys import key_tuple
from .sidecar import SIDECAR_PATH

__all__ = [
    "CACHE_FORMAT",
    "MANIFEST",
    "resolve_cache_dir",
    "fingerprint",
    "entry_name",
    "build_cache",
    "read_manifest",
    "load_cache",
    "build_dropped",
]

CACHE_FORMAT = 1
MANIFEST = "manifest.json"
_SIGNALS = {
    "next.reward": torch.float32,
    "next.done": torch.bool,
    "next.terminated": torch.bool,
    "next.truncated": torch.bool,
    "next.success": torch.bool,
}
_CHECKED_PREFIXES = ("action", "observation.")
_CHUNK = 1 << 16


def resolve_cache_dir(cache_dir: str | Path | None) -> Path:
    """`cache_dir`, else `$MANIPAGENTS_CACHE`, else `<user cache dir>/manipagents/datasets`."""
    if cache_dir is not None:
        return Path(cache_dir)
    if os.environ.get("MANIPAGENTS_CACHE"):
        return Path(os.environ["MANIPAGENTS_CACHE"])
    import platformdirs

    return Path(platformdirs.user_cache_dir("manipagents")) / "datasets"


def fingerprint(root: Path) -> str:
    """A cheap content key: metadata files are hashed, other files contribute their
    relative path, size and modification time (the sidecar is read on every open and
    does not take part)."""
    h = hashlib.blake2b(digest_size=12)
    h.update(f"cache-format-{CACHE_FORMAT}".encode())
    for path in dataset_files(root):
        rel = path.relative_to(root).as_posix()
        if rel == SIDECAR_PATH:
            continue
        st = path.stat()
        h.update(rel.encode() + b"\0")
        if rel.startswith("meta/") and path.suffix in (".json", ".jsonl"):
            h.update(path.read_bytes())
        else:
            h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def entry_name(root: Path, key: str) -> str:
    """Cache folder name of the dataset `root` with content key `key`."""
    return f"{re.sub(r'[^A-Za-z0-9_.-]+', '_', root.resolve().name) or 'dataset'}-{key}"


# --------------------------------------------------------------------------- build


class _Converter:
    """Streams one `DatasetLayout` into memory-mapped storage under `dest`."""

    def __init__(self, layout: DatasetLayout, dest: Path, *, tolerance_s: float):
        self.layout = layout
        self.info = layout.info
        self.dest = dest
        self.tolerance_s = tolerance_s
        self.lengths = np.array([e.length for e in layout.episodes], dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.n = int(self.lengths.sum())
        self.features = {n: f for n, f in self.info.features.items() if f.dtype != "string"}

    # storage ---------------------------------------------------------------
    def _template(self) -> TensorDict:
        n, shapes = self.n, {}
        for name, spec in self.features.items():
            if name in _SIGNALS:
                shapes[("next",) + (name.split(".", 1)[1],)] = ((1,), _SIGNALS[name])
            else:
                shapes[spec.key] = (spec.row_shape, _torch_dtype(spec.numpy_dtype))
        shapes[("next", "reward")] = ((1,), torch.float32)
        for flag in ("terminated", "truncated", "done"):
            shapes[("next", flag)] = ((1,), torch.bool)
        shapes["is_init"] = ((1,), torch.bool)
        for key in self.next_observation_keys():
            spec = self.features[key]
            shapes[("next",) + key_tuple(spec.key)] = (spec.row_shape, _torch_dtype(spec.numpy_dtype))
        td = TensorDict({}, batch_size=[n])
        for key, (shape, dtype) in shapes.items():
            td.set(key, torch.zeros((), dtype=dtype).expand(n, *shape))
        return td

    def next_observation_keys(self) -> list[str]:
        return [
            name for name, spec in self.features.items()
            if name.startswith("observation.") and not spec.is_visual
        ]

    def run(self, progress: Callable[[int], None]) -> dict[str, Any]:
        self.td = self._template().memmap_like(str(self.dest / "data"))
        self.next_index = MemoryMappedTensor.empty(
            (self.n,), dtype=torch.int64, filename=str(self.dest / "next_index.memmap")
        )
        self._read_parquet(progress)
        self._check_rows()
        invalid = self._find_invalid()
        for key in self.info.video_features:
            self._read_video(key, progress)
        self._derive()
        return {
            "cache_format": CACHE_FORMAT,
            "root": str(self.info.root),
            "codebase_version": self.info.codebase_version,
            "fps": self.info.fps,
            "robot_type": self.info.robot_type,
            "features": {n: f.to_json() for n, f in self.info.features.items()},
            "tasks": {str(k): v for k, v in self.layout.tasks.items()},
            "stats": stats_to_json(self.layout.stats),
            "episode_ids": [e.episode_index for e in self.layout.episodes],
            "episode_lengths": self.lengths.tolist(),
            "num_frames": self.n,
            "invalid": invalid,
        }

    # parquet -----------------------------------------------------------------
    def _read_parquet(self, progress: Callable[[int], None]) -> None:
        import pyarrow.parquet as pq

        from .parquet import check_schema

        columns = [n for n in self.info.column_features if n in self.features]
        has_images = any(self.features[n].dtype == "image" for n in columns)
        by_file: dict[Path, list] = {}
        for ep in self.layout.episodes:
            by_file.setdefault(ep.data_file, []).append(ep)
        row = 0
        for path, eps in by_file.items():
            expected = sum(e.length for e in eps)
            with reading(path, "the parquet data"):
                pf = pq.ParquetFile(path, page_checksum_verification=True)
                check_schema(pf.schema_arrow, self.features, path)
                if pf.metadata.num_rows != expected:
                    raise DatasetError(
                        f"{path}: holds {pf.metadata.num_rows} rows but the episode metadata gives "
                        f"{expected} frames to its episode(s) {[e.episode_index for e in eps][:10]}"
                    )
                first = row
                for batch in pf.iter_batches(batch_size=256 if has_images else _CHUNK, columns=columns):
                    if row + batch.num_rows > first + expected:
                        break
                    self._write_batch(batch, row, path, columns)
                    row += batch.num_rows
                    progress(batch.num_rows)
                if row != first + expected:
                    raise DatasetError(
                        f"{path}: its pages hold another number of rows than the {expected} its footer gives"
                    )

    def _write_batch(self, batch, row: int, path: Path, columns: list[str]) -> None:
        from .images import decode_image_column
        from .parquet import column_to_numpy

        n = batch.num_rows
        for name in columns:
            spec = self.features[name]
            dst = self._dest(name)[row:row + n].numpy()
            if spec.dtype == "image":
                decode_image_column(
                    batch.column(name), spec, dst, base=self.info.root,
                    where=lambda i: f"{path}, {self._describe_row(row + i)}",
                )
            else:
                dst[...] = column_to_numpy(batch.column(name), spec, path).reshape(dst.shape)

    def _dest(self, name: str) -> torch.Tensor:
        if name in _SIGNALS:
            return self.td.get(("next", name.split(".", 1)[1]))
        return self.td.get(self.features[name].key)

    def _describe_row(self, row: int) -> str:
        pos = int(np.searchsorted(self.starts, row, side="right") - 1)
        ep = self.layout.episodes[pos]
        return f"episode {ep.episode_index}, frame {row - int(self.starts[pos])}"

    def _check_rows(self) -> None:
        positions = np.repeat(np.arange(len(self.lengths)), self.lengths)
        ids = np.array([e.episode_index for e in self.layout.episodes], dtype=np.int64)
        episode = self.td.get("episode").numpy()
        bad = np.flatnonzero(episode != ids[positions])
        if len(bad):
            r = int(bad[0])
            ep = self.layout.episodes[positions[r]]
            raise DatasetError(
                f"{ep.data_file}: row {r - int(self.starts[positions[r]])} of episode "
                f"{ep.episode_index}'s {ep.length} frames (per the episode metadata) has "
                f"episode_index {int(episode[r])}: the per-episode lengths disagree with the data"
            )
        frame = self.td.get("frame_index").numpy()
        expected = np.arange(self.n) - self.starts[positions]
        bad = np.flatnonzero(frame != expected)
        if len(bad):
            r = int(bad[0])
            ep = self.layout.episodes[positions[r]]
            raise DatasetError(
                f"{ep.data_file}: frame_index of episode {ep.episode_index} is not contiguous: "
                f"expected {int(expected[r])} at its row {int(expected[r])}, found {int(frame[r])} "
                f"(frame_index must run 0..{ep.length - 1})"
            )

    def _find_invalid(self) -> dict[str, str]:
        """Episodes with NaN or inf in an action or observation: `{position: reason}`."""
        invalid: dict[str, str] = {}
        for name, spec in self.features.items():
            if spec.is_visual or not name.startswith(_CHECKED_PREFIXES) or spec.numpy_dtype.kind != "f":
                continue
            values = self._dest(name)
            for a in range(0, self.n, _CHUNK):
                block = values[a:a + _CHUNK].reshape(min(_CHUNK, self.n - a), -1)
                rows = torch.nonzero(~torch.isfinite(block).all(-1)).flatten().numpy() + a
                for r in rows:
                    pos = int(np.searchsorted(self.starts, r, side="right") - 1)
                    invalid.setdefault(str(pos), f"NaN or inf in {name!r} ({self._describe_row(int(r))})")
        return invalid

    # video -------------------------------------------------------------------
    def _read_video(self, key: str, progress: Callable[[int], None]) -> None:
        from .video import decode_at_timestamps

        spec = self.features[key]
        dst = self.td.get(spec.key).numpy()
        timestamp = self.td.get("timestamp").numpy()
        files: dict[Path, list[int]] = {}
        for pos, ep in enumerate(self.layout.episodes):
            files.setdefault(ep.videos[key][0], []).append(pos)
        for path, positions in files.items():
            rows = np.concatenate([np.arange(self.starts[p], self.starts[p] + self.lengths[p]) for p in positions])
            offsets = np.repeat([self.layout.episodes[p].videos[key][1] for p in positions], self.lengths[positions])
            queries = offsets + timestamp[rows].astype(np.float64)

            def write(i: int, frame: np.ndarray, rows=rows) -> None:
                dst[rows[i]] = frame

            decode_at_timestamps(
                path, queries, write, shape=spec.shape, tolerance_s=self.tolerance_s,
                where=lambda i, rows=rows: f"{key!r}, {self._describe_row(int(rows[i]))}",
            )
            progress(len(rows))

    # derived -----------------------------------------------------------------
    def _derive(self) -> None:
        has = set(self.features)
        last_rows = self.starts + self.lengths - 1
        rows = torch.arange(self.n)
        nxt = rows + 1
        nxt[torch.from_numpy(last_rows)] = torch.from_numpy(last_rows)
        self.next_index.copy_(nxt)
        last = torch.zeros(self.n, 1, dtype=torch.bool)
        last[torch.from_numpy(last_rows)] = True
        first = torch.zeros(self.n, 1, dtype=torch.bool)
        first[torch.from_numpy(self.starts)] = True
        self.td.get("is_init").copy_(first)
        done, terminated, truncated = (self.td.get(("next", k)) for k in ("done", "terminated", "truncated"))
        if "next.terminated" not in has:
            terminated.copy_(done if "next.done" in has else torch.zeros_like(terminated))
        if "next.truncated" not in has:
            truncated.copy_(last & ~terminated)
        done.copy_(terminated | truncated | last)
        for name in self.next_observation_keys():
            key = self.features[name].key
            src, out = self.td.get(key), self.td.get(("next",) + key_tuple(key))
            for a in range(0, self.n, _CHUNK):
                out[a:a + _CHUNK] = src[nxt[a:a + _CHUNK]]


def _torch_dtype(dtype: np.dtype) -> torch.dtype:
    return torch.from_numpy(np.zeros(0, dtype=dtype)).dtype


def build_cache(
    layout: DatasetLayout, entry: Path, *, tolerance_s: float, rebuild: bool = False
) -> None:
    """Convert `layout` into `entry` (a cache folder), atomically."""
    from tqdm.auto import tqdm

    if not layout.episodes:
        raise DatasetError(f"{layout.info.root}: the dataset holds no episode")
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", dir=entry.parent))
    try:
        total = sum(e.length for e in layout.episodes) * (1 + len(layout.info.video_features))
        with tqdm(total=total, unit="frame", desc=f"Converting {layout.info.root.name}", leave=False) as bar:
            manifest = _Converter(layout, tmp, tolerance_s=tolerance_s).run(bar.update)
        (tmp / MANIFEST).write_text(json.dumps(manifest))
        _publish(tmp, entry, replace=rebuild)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _publish(tmp: Path, entry: Path, *, replace: bool) -> None:
    """Rename `tmp` to `entry`; an existing entry is kept unless `replace`."""
    if entry.exists():
        if not replace and (entry / MANIFEST).is_file():
            return
        trash = entry.with_name(f".{entry.name}.old-{os.getpid()}")
        os.replace(entry, trash)
        shutil.rmtree(trash, ignore_errors=True)
    try:
        os.replace(tmp, entry)
    except OSError:
        if not (entry / MANIFEST).is_file():  # not a concurrent converter's finished entry
            raise


def read_manifest(entry: Path) -> dict[str, Any] | None:
    """The manifest of a finished cache entry, or `None` when absent or stale."""
    try:
        manifest = json.loads((entry / MANIFEST).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return manifest if manifest.get("cache_format") == CACHE_FORMAT else None


def load_cache(entry: Path, num_frames: int) -> tuple[TensorDictBase, torch.Tensor]:
    """Map the stored TensorDict and `next_index` of a cache entry."""
    data = TensorDict.load_memmap(str(entry / "data"))
    next_index = MemoryMappedTensor.from_filename(
        str(entry / "next_index.memmap"), dtype=torch.int64, shape=torch.Size([num_frames])
    )
    return data, next_index


def build_dropped(entry: Path, manifest: dict[str, Any], drop: list[int]) -> Path:
    """Build (once) `entry/dropped` holding the rows of the episodes not in `drop`."""
    out = entry / "dropped"
    if read_manifest(out) is not None:
        return out
    lengths = np.asarray(manifest["episode_lengths"], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    dropped = set(drop)
    keep = [p for p in range(len(lengths)) if p not in dropped]
    if not keep:
        raise DatasetError(f"{manifest['root']}: every episode holds NaN or inf values; nothing to keep")
    rows = torch.from_numpy(np.concatenate([np.arange(starts[p], starts[p] + lengths[p]) for p in keep]))
    data, _ = load_cache(entry, int(lengths.sum()))
    tmp = Path(tempfile.mkdtemp(prefix=".dropped.", dir=entry))
    try:
        template = TensorDict({}, batch_size=[len(rows)])
        for key, value in data.items(True, True):
            template.set(key, torch.zeros((), dtype=value.dtype).expand(len(rows), *value.shape[1:]))
        kept = template.memmap_like(str(tmp / "data"))
        for key in kept.keys(True, True):
            src, dst = data.get(key), kept.get(key)
            for a in range(0, len(rows), _CHUNK):
                dst[a:a + _CHUNK] = src[rows[a:a + _CHUNK]]
        new_lengths = lengths[keep]
        new_starts = np.concatenate([[0], np.cumsum(new_lengths)[:-1]])
        nxt = torch.arange(len(rows)) + 1
        last = torch.from_numpy(new_starts + new_lengths - 1)
        nxt[last] = last
        MemoryMappedTensor.from_tensor(nxt, filename=str(tmp / "next_index.memmap"))
        sub = dict(manifest)
        sub.update(
            episode_ids=[manifest["episode_ids"][p] for p in keep],
            episode_lengths=new_lengths.tolist(),
            num_frames=len(rows),
            kept_positions=keep,
            all_episode_ids=manifest["episode_ids"],
            invalid={},
        )
        (tmp / MANIFEST).write_text(json.dumps(sub))
        _publish(tmp, out, replace=False)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
