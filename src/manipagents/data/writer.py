"""Write episodes as a LeRobot v3.0 dataset that lerobot's `LeRobotDataset` loads.

>>> import pathlib, tempfile
>>> import numpy as np
>>> root = pathlib.Path(tempfile.mkdtemp()) / "demo"
>>> w = LeRobotWriter(root, fps=20, features={
...     "observation.state": {"dtype": "float32", "shape": (3,)},
...     "action": {"dtype": "float32", "shape": (2,)}})
>>> w.add_episode({"observation.state": np.zeros((5, 3), np.float32),
...                "action": np.zeros((5, 2), np.float32)}, task="reach")
>>> w.finalize() == root
True

Episodes are written as they are added (parquet row groups of a few episodes, frames
appended to one mp4 stream per video feature), so memory holds about one episode at a
time. The dataset is assembled in a hidden folder next to `root` and renamed into
place by `LeRobotWriter.finalize`, which also records the SHA-256 of every file in
`meta/checksums.json` (see `manipagents.data.checksums`), so a damaged file is found
when the dataset is opened instead of loading with wrong values.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tensordict import is_tensor_collection

from .checksums import write_checksums
from .episode_stats import aggregate_stats, episode_stats
from .errors import DatasetError, suggest
from .format import DEFAULT_FEATURES, INFO_PATH, STATS_PATH, VISUAL_DTYPES, FeatureSpec, parse_feature, stats_to_json
from .keys import key_to_feature
from .parquet import numpy_to_arrow
from .reader_v3 import DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, EPISODES_DIR, TASKS_PATH
from .sidecar import write_sidecar
from .splits import make_splits

__all__ = ["LeRobotWriter"]

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000


class LeRobotWriter:
    """Write episodes to a LeRobot v3.0 dataset folder.

    Args:
        root: the dataset folder to create.
        fps: frames per second (timestamps are `frame_index / fps`).
        features: `name -> {"dtype", "shape", "names"}` in LeRobot's convention, e.g.
            `"observation.images.agentview": {"dtype": "video", "shape": (84, 84, 3)}`.
            The default columns (`timestamp`, `frame_index`, `episode_index`,
            `index`, `task_index`) are added by the writer.
        robot_type: recorded in `info.json`.
        image_mode: how every visual feature is stored: `"video"` (mp4, lossy) or
            `"image"` (PNG in parquet, lossless).
        video_codec: a PyAV encoder name (`"libx264"`, `"libsvtav1"`, ...).
        video_options: encoder options overriding LeRobot's `{"g": "2", "crf": "30"}`.
        overwrite: replace an existing dataset at `root` when finalizing.
        data_file_size_mb / video_file_size_mb: start a new file once one grows past this.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        image_mode: str = "video",
        video_codec: str = "libx264",
        video_options: Mapping[str, str] | None = None,
        overwrite: bool = False,
        data_file_size_mb: float = 100,
        video_file_size_mb: float = 200,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise FileExistsError(f"{self.root} exists and is not empty; pass overwrite=True to replace it")
        if image_mode not in VISUAL_DTYPES:
            raise ValueError(f"image_mode must be 'video' or 'image', got {image_mode!r}")
        if not isinstance(fps, int) or fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps!r}")
        self.fps = fps
        self.robot_type = robot_type
        self.overwrite = overwrite
        self.video_codec = video_codec
        self.video_options = dict(video_options or {})
        self.data_file_size_mb, self.video_file_size_mb = data_file_size_mb, video_file_size_mb
        self.data_limit = data_file_size_mb * 2**20
        self.video_limit = video_file_size_mb * 2**20
        self.features = self._parse_features(features, image_mode)
        self.specs = {**self.features, **{n: parse_feature(n, f, "defaults") for n, f in DEFAULT_FEATURES.items()}}
        if self.video_features:
            _check_codec(video_codec)
        self.tmp = self.root.parent / f".{self.root.name}.partial-{os.getpid()}"
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True)
        self.task_index: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.episode_info: list[dict[str, Any]] = []
        self.episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        self.num_frames = 0
        self._data = _ParquetSink(self.tmp, self.data_limit)
        self._videos = {k: _FileRoller(self.video_limit) for k in self.video_features}
        self._encoders: dict[str, Any] = {}
        self._video_info: dict[str, dict] = {}
        self._finalized = False

    @staticmethod
    def _parse_features(features: Mapping[str, Mapping[str, Any]], image_mode: str) -> dict[str, FeatureSpec]:
        out = {}
        for name, spec in features.items():
            if "/" in name:
                raise ValueError(f"feature name {name!r} must not contain '/'")
            if name in DEFAULT_FEATURES:
                raise ValueError(f"feature {name!r} is written by the writer itself; do not declare it")
            spec = dict(spec)
            spec.setdefault("names", None)
            if spec.get("dtype") in VISUAL_DTYPES:
                spec["dtype"] = image_mode
            parsed = parse_feature(name, spec, "LeRobotWriter features")
            if parsed.dtype == "string":
                raise ValueError(f"feature {name!r}: string features are not supported by the writer")
            if parsed.is_visual and parsed.shape[-1] != 3:
                raise ValueError(f"visual feature {name!r} must have 3 channels (H, W, 3), got {parsed.shape}")
            out[name] = parsed
        if not out:
            raise ValueError("features must declare at least one feature")
        return out

    @property
    def video_features(self) -> list[str]:
        return [n for n, f in self.features.items() if f.dtype == "video"]

    # ------------------------------------------------------------------ episodes
    def add_episode(self, frames: Any, *, task: str, info: Mapping[str, Any] | None = None) -> None:
        """Write one episode.

        Args:
            frames: a TensorDict `[T]` holding every declared feature at its nested key
                (`("observation", "state")`; other entries are ignored), or a mapping
                `feature name -> array [T, *shape]`. Visual features are uint8
                `[T, H, W, 3]`.
            task: the task string of the episode.
            info: extras kept for this episode in `meta/manipagents.json`.
        """
        if self._finalized:
            raise RuntimeError("the writer is finalized; create a new one to write more episodes")
        index = len(self.episodes)
        values = {name: self._value(frames, spec, index) for name, spec in self.features.items()}
        lengths = {v.shape[0] for v in values.values()}
        if len(lengths) != 1 or 0 in lengths:
            sizes = {n: v.shape[0] for n, v in values.items()}
            raise DatasetError(f"episode {index}: features must hold the same positive number of frames, got {sizes}")
        (length,) = lengths
        task_index = self.task_index.setdefault(str(task), len(self.task_index))
        values.update(
            timestamp=(np.arange(length) / self.fps).astype(np.float32),
            frame_index=np.arange(length, dtype=np.int64),
            episode_index=np.full(length, index, dtype=np.int64),
            index=np.arange(self.num_frames, self.num_frames + length, dtype=np.int64),
            task_index=np.full(length, task_index, dtype=np.int64),
        )
        meta = {"episode_index": index, "tasks": [str(task)], "length": length}
        meta.update(self._write_rows(values))
        for key in self.video_features:
            meta.update(self._write_video(key, values[key]))
        meta["dataset_from_index"], meta["dataset_to_index"] = self.num_frames, self.num_frames + length
        stats = episode_stats(values, {n for n, spec in self.specs.items() if spec.is_visual})
        for name, s in stats.items():
            for k, v in s.items():
                meta[f"stats/{name}/{k}"] = v.tolist()
        meta["meta/episodes/chunk_index"], meta["meta/episodes/file_index"] = 0, 0
        self.episodes.append(meta)
        self.episode_stats.append(stats)
        self.episode_info.append(dict(info or {}))
        self.num_frames += length

    def _value(self, frames: Any, spec: FeatureSpec, index: int) -> np.ndarray:
        if is_tensor_collection(frames):
            value = frames.get(spec.key, None)
            if value is None:
                names = [key_to_feature(k) for k in frames.keys(True, True)]
                raise DatasetError(
                    f"episode {index}: feature {spec.name!r} (key {spec.key!r}) is missing from the "
                    f"TensorDict{suggest(spec.name, names)}"
                )
        else:
            if spec.name not in frames:
                raise DatasetError(
                    f"episode {index}: feature {spec.name!r} is missing{suggest(spec.name, frames)}"
                )
            value = frames[spec.name]
        if hasattr(value, "detach"):
            value = value.detach().cpu().numpy()
        value = np.asarray(value)
        shape = spec.shape
        if spec.is_scalar and value.ndim == 1:
            value = value.reshape(-1, *shape)
        if value.shape[1:] != shape:
            raise DatasetError(
                f"episode {index}: feature {spec.name!r} has shape {value.shape}; expected "
                f"[T, {', '.join(map(str, shape))}]"
            )
        if spec.is_visual and value.dtype != np.uint8:
            raise DatasetError(f"episode {index}: visual feature {spec.name!r} must be uint8, got {value.dtype}")
        return value.astype(spec.numpy_dtype, copy=False)

    def _write_rows(self, values: dict[str, np.ndarray]) -> dict[str, int]:
        from .images import encode_png_column

        columns, fields = [], []
        for name, spec in self.specs.items():
            if spec.dtype == "video":
                continue
            arr = encode_png_column(values[name]) if spec.dtype == "image" else numpy_to_arrow(values[name], spec)
            columns.append(arr)
            fields.append(pa.field(name, arr.type))
        table = pa.Table.from_arrays(columns, schema=pa.schema(fields))
        chunk, file = self._data.append(table)
        return {"data/chunk_index": chunk, "data/file_index": file}

    def _write_video(self, key: str, frames: np.ndarray) -> dict[str, Any]:
        from .video import VideoEncoder

        roller = self._videos[key]
        encoder = self._encoders.get(key)
        if roller.roll(encoder.bytes if encoder else 0, absolute=True) and encoder is not None:
            self._close_video(key)
            encoder = None
        chunk, file = roller.position
        if encoder is None:
            path = self.tmp / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            h, w, _ = self.features[key].shape
            encoder = VideoEncoder(
                path, fps=self.fps, height=h, width=w, codec=self.video_codec, options=self.video_options
            )
            self._encoders[key] = encoder
        start = encoder.frames / self.fps
        encoder.encode(frames)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": start,
            f"videos/{key}/to_timestamp": encoder.frames / self.fps,
        }

    def _close_video(self, key: str) -> None:
        from .video import video_info

        encoder = self._encoders.pop(key)
        encoder.close()
        self._video_info.setdefault(key, video_info(encoder.path))

    # ------------------------------------------------------------------ finalize
    def finalize(
        self,
        *,
        splits: Mapping[str, Sequence[int]] | None = None,
        filter_keys: Mapping[str, Sequence[int]] | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> Path:
        """Write the metadata and move the dataset to `root`; returns `root`.

        Args:
            splits: `name -> episode positions`. By default a 90/10 train/valid split by
                episode ([`make_splits`][manipagents.data.splits.make_splits], seed
                `meta["split_seed"]` or 0), stratified within the filter keys named in
                `meta["split_groups"]` (disjoint groups such as operators).
            filter_keys: named subsets of episode positions (`"better"`, `"20_percent"`).
            meta: dataset-level extras kept in `meta/manipagents.json` (env metadata).
        """
        if self._finalized:
            raise RuntimeError("finalize() was already called")
        num = len(self.episodes)
        if num == 0:
            raise DatasetError(f"{self.root}: no episode was added; nothing to finalize")
        filter_keys = {str(k): [int(e) for e in v] for k, v in (filter_keys or {}).items()}
        meta = dict(meta or {})
        if splits is None:
            groups = {g: filter_keys[g] for g in meta.get("split_groups", []) if g in filter_keys}
            meta.setdefault("split_seed", 0)
            splits = make_splits(num, groups or None, seed=int(meta["split_seed"]))
        splits = {str(k): [int(e) for e in v] for k, v in splits.items()}
        for what, groups in (("splits", splits), ("filter_keys", filter_keys)):
            for name, members in groups.items():
                bad = [e for e in members if not 0 <= e < num]
                if bad:
                    raise DatasetError(f"{what}[{name!r}] holds positions {bad[:5]} outside 0..{num - 1}")
        self._data.close()
        for key in list(self._encoders):
            self._close_video(key)
        self._write_episodes()
        self._write_tasks()
        stats = stats_to_json(aggregate_stats(self.episode_stats))
        (self.tmp / STATS_PATH).write_text(json.dumps(stats, indent=2))
        (self.tmp / INFO_PATH).write_text(json.dumps(self._info(splits), indent=2))
        write_sidecar(self.tmp, splits=splits, filter_keys=filter_keys, episode_info=self.episode_info, meta=meta)
        write_checksums(self.tmp)
        if self.root.exists():
            if not self.overwrite and any(self.root.iterdir()):
                raise FileExistsError(f"{self.root} appeared while writing; pass overwrite=True to replace it")
            shutil.rmtree(self.root)
        self.root.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.tmp, self.root)
        self._finalized = True
        return self.root

    def abort(self) -> None:
        """Discard everything written so far."""
        self._data.close()
        for encoder in self._encoders.values():
            encoder.close()
        self._encoders.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._finalized = True

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not self._finalized:
            self.abort()

    def _write_episodes(self) -> None:
        path = self.tmp / EPISODES_DIR / "chunk-000" / "file-000.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), path, compression="snappy")

    def _write_tasks(self) -> None:
        tasks = sorted(self.task_index.items(), key=lambda kv: kv[1])
        pandas_meta = {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": None},
                {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": None},
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.0.0",
        }
        table = pa.table(
            {"task_index": pa.array([i for _, i in tasks], pa.int64()),
             "__index_level_0__": pa.array([t for t, _ in tasks], pa.string())}
        ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
        pq.write_table(table, self.tmp / TASKS_PATH)

    def _info(self, splits: dict[str, list[int]]) -> dict[str, Any]:
        features = {}
        for name, spec in self.specs.items():
            entry = spec.to_json()
            if spec.dtype == "video":
                entry["info"] = self._video_info[name]
            features[name] = entry
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.num_frames,
            "total_tasks": len(self.task_index),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.data_file_size_mb,
            "video_files_size_in_mb": self.video_file_size_mb,
            "fps": self.fps,
            "splits": splits,
            "data_path": DEFAULT_DATA_PATH,
            "video_path": DEFAULT_VIDEO_PATH if self.video_features else None,
            "features": features,
        }


class _ParquetSink:
    """Appends episode tables to `data/chunk-XXX/file-XXX.parquet` files.

    Episodes are buffered into row groups of about `ROW_GROUP_BYTES` (one parquet write
    per episode would dominate the cost of small episodes); a new file starts once the
    current one holds more than `limit` bytes.
    """

    ROW_GROUP_BYTES = 16 * 2**20

    def __init__(self, root: Path, limit: float) -> None:
        self.root = root
        self.roller = _FileRoller(limit)
        self.writer: pq.ParquetWriter | None = None
        self.pending: list[pa.Table] = []
        self.pending_bytes = 0
        self.position = self.roller.position  # (chunk, file) of the file being filled

    def append(self, table: pa.Table) -> tuple[int, int]:
        """Queue one episode's rows; returns the (chunk, file) index they land in."""
        nbytes = table.nbytes
        if self.roller.roll(nbytes):
            self.close()
            self.position = self.roller.position
        self.pending.append(table)
        self.pending_bytes += nbytes
        if self.pending_bytes >= self.ROW_GROUP_BYTES:
            self._flush()
        return self.position

    def _flush(self) -> None:
        if not self.pending:
            return
        if self.writer is None:
            chunk, file = self.position
            path = self.root / DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            schema = self.pending[0].schema
            # dictionary pages pay off for integer columns (indices) but not for floats
            integers = [f.name for f in schema if pa.types.is_integer(f.type) or pa.types.is_boolean(f.type)]
            self.writer = pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=integers)
        self.writer.write_table(pa.concat_tables(self.pending))
        self.pending, self.pending_bytes = [], 0

    def close(self) -> None:
        self._flush()
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _FileRoller:
    """Tracks the (chunk, file) index of the file being written and when to start the next."""

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self.size = 0.0
        self.position = (0, 0)
        self.used = False

    def roll(self, nbytes: float, *, absolute: bool = False) -> bool:
        """Account for `nbytes` more (or, with `absolute`, a file now `nbytes` large);
        return True when a new file was started."""
        size = nbytes if absolute else self.size + nbytes
        rolled = self.used and size > self.limit
        if rolled:
            chunk, file = self.position
            self.position = (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)
            size = 0.0 if absolute else nbytes
        self.size, self.used = size, True
        return rolled


def _check_codec(codec: str) -> None:
    import av

    try:
        av.codec.Codec(codec, "w")
    except Exception as err:  # PyAV raises its own UnknownCodecError here
        raise ValueError(f"video_codec {codec!r} is not an encoder available to PyAV: {err}") from None
