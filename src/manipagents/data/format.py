"""The LeRobot dataset format: `meta/info.json`, feature specs and the episode layout.

A LeRobot dataset folder holds `meta/info.json` (`codebase_version`, `fps`, the
`features` with their dtype, shape and names), per-frame parquet files under
`data/`, episode metadata under `meta/` and, for `video` features, mp4 files under
`videos/`. Versions v3.0 (several episodes per file) and v2.1 / v2.0 (one file per
episode) are supported; both are described by the same `DatasetLayout`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .boundary import reading
from .errors import DatasetError
from .keys import NestedKey, feature_to_key
from .schema import FEATURE_SCHEMA, INFO_SCHEMA, validate

__all__ = [
    "FeatureSpec",
    "DatasetInfo",
    "EpisodeEntry",
    "DatasetLayout",
    "read_info",
    "read_json",
    "stats_from_json",
    "stats_to_json",
    "DEFAULT_FEATURES",
    "SUPPORTED_VERSIONS",
    "VISUAL_DTYPES",
    "INFO_PATH",
    "STATS_PATH",
]

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
SUPPORTED_VERSIONS = ("v3.0", "v2.1", "v2.0")
VISUAL_DTYPES = ("image", "video")

# Columns every LeRobot dataset carries; they are stored per row as scalars.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}

# TensorDict key of a feature whose name does not follow the dotted rule.
_KEY_OVERRIDES: dict[str, NestedKey] = {"episode_index": "episode"}
_CHANNEL_NAMES = ("channel", "channels", "c", "rgb")


@dataclass(frozen=True)
class FeatureSpec:
    """One feature of a dataset as declared in `meta/info.json`.

    Attributes:
        name: the LeRobot feature name (`"observation.images.front"`).
        dtype: `"float32"`, `"int64"`, `"bool"`, ... or `"image"` / `"video"` /
            `"string"`.
        shape: the shape of one frame's value. Visual features are always given as
            `(height, width, channels)`, whatever order `info.json` declares.
        names: the declared names of the dimensions (list, dict or `None`).
        key: the TensorDict key the feature is stored under (dots split; the
            `episode_index` column is stored as `"episode"`).
        info: extra declared fields (e.g. the `video.*` codec info), or `{}`.
    """

    name: str
    dtype: str
    shape: tuple[int, ...]
    names: list | dict | None = None
    key: NestedKey = ""
    info: dict = field(default_factory=dict)

    @property
    def is_visual(self) -> bool:
        return self.dtype in VISUAL_DTYPES

    @property
    def numpy_dtype(self) -> np.dtype:
        """The numpy dtype of the stored values (`uint8` for images and videos)."""
        if self.is_visual:
            return np.dtype(np.uint8)
        return np.dtype(self.dtype)

    @property
    def is_scalar(self) -> bool:
        """Whether the parquet column holds one scalar per row (shape `()` or `(1,)`)."""
        return self.shape in ((), (1,))

    @property
    def row_shape(self) -> tuple[int, ...]:
        """Shape of one row in the TensorDict: `()` for the default columns and for
        shape-`()` features, the declared shape otherwise."""
        if self.name in DEFAULT_FEATURES or self.shape == ():
            return ()
        return self.shape

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"dtype": self.dtype, "shape": list(self.shape), "names": self.names}
        if self.info:
            out["info"] = self.info
        return out


def feature_key(name: str) -> NestedKey:
    """TensorDict key of a feature (`episode_index` → `"episode"`, else dots split)."""
    return _KEY_OVERRIDES.get(name, feature_to_key(name))


def parse_feature(name: str, spec: Any, where: str) -> FeatureSpec:
    """Validate one `features` entry of `info.json` and build its `FeatureSpec`."""
    validate(spec, FEATURE_SCHEMA, where, prefix=f"features.{name}.")
    dtype = spec["dtype"]
    shape = tuple(int(s) for s in spec["shape"])
    if dtype not in (*VISUAL_DTYPES, "string"):
        try:
            np.dtype(dtype)
        except TypeError:
            raise DatasetError(
                f"{where}: feature {name!r} has dtype {dtype!r}; expected a numpy dtype name "
                "('float32', 'int64', 'bool', ...), 'image', 'video' or 'string'"
            ) from None
    names = spec.get("names")
    if dtype in VISUAL_DTYPES:
        shape, names = _hwc(name, shape, names, where)
    extra = {k: v for k, v in spec.items() if k not in ("dtype", "shape", "names")}
    info = extra.get("info") or extra.get("video_info") or {}
    return FeatureSpec(name, dtype, shape, names, feature_key(name), dict(info))


def _hwc(name: str, shape: tuple[int, ...], names: Any, where: str) -> tuple[tuple[int, ...], list]:
    """Return a visual feature's shape as (height, width, channels)."""
    if len(shape) != 3:
        raise DatasetError(
            f"{where}: visual feature {name!r} has shape {shape}; expected 3 dimensions "
            "(height, width, channels)"
        )
    channels_first = (
        isinstance(names, list) and len(names) == 3 and str(names[0]).lower() in _CHANNEL_NAMES
    ) or (not isinstance(names, list) and shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4))
    if channels_first:
        shape = (shape[1], shape[2], shape[0])
    return shape, ["height", "width", "channels"]


@dataclass(frozen=True)
class DatasetInfo:
    """The parsed `meta/info.json` of a dataset."""

    root: Path
    codebase_version: str
    fps: int
    robot_type: str | None
    total_episodes: int
    total_frames: int
    features: dict[str, FeatureSpec]
    raw: dict[str, Any]

    @property
    def data_path(self) -> str | None:
        return self.raw.get("data_path")

    @property
    def video_path(self) -> str | None:
        return self.raw.get("video_path")

    @property
    def chunks_size(self) -> int:
        return int(self.raw.get("chunks_size") or 1000)

    @property
    def video_features(self) -> list[str]:
        return [n for n, f in self.features.items() if f.dtype == "video"]

    @property
    def column_features(self) -> list[str]:
        """Features stored as parquet columns (everything but videos and strings)."""
        return [n for n, f in self.features.items() if f.dtype not in ("video", "string")]


def read_json(path: Path) -> Any:
    """Load a JSON file, raising `DatasetError` naming the file when it is missing or invalid."""
    if not path.is_file():
        raise DatasetError(f"{path} not found")
    with reading(path, "the JSON file"):
        return json.loads(path.read_bytes().decode("utf-8"))


def read_info(root: str | Path) -> DatasetInfo:
    """Read and validate `meta/info.json` of the dataset folder `root`."""
    root = Path(root)
    path = root / INFO_PATH
    if not path.is_file():
        what = "folder does not exist" if not root.exists() else "file is missing"
        raise DatasetError(
            f"{path}: {what}; expected a LeRobot dataset folder with meta/info.json, "
            "data/ and meta/ (format v2.0, v2.1 or v3.0)"
        )
    raw = read_json(path)
    validate(raw, INFO_SCHEMA, str(path))
    version = raw["codebase_version"]
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{path}: codebase_version {version!r} is not supported; this reader supports "
            f"{', '.join(SUPPORTED_VERSIONS)} (convert older datasets with LeRobot's "
            "conversion scripts first)"
        )
    for name, placeholders in _PATH_PLACEHOLDERS[version[:2]].items():
        _check_template(raw.get(name), name, placeholders, path)
    features = {name: parse_feature(name, spec, str(path)) for name, spec in raw["features"].items()}
    for name in ("episode_index", "frame_index", "timestamp"):
        if name not in features:
            raise DatasetError(f"{path}: feature {name!r} is not declared; every LeRobot dataset has it")
    return DatasetInfo(
        root=root,
        codebase_version=version,
        fps=int(raw["fps"]),
        robot_type=raw.get("robot_type"),
        total_episodes=raw["total_episodes"],
        total_frames=raw["total_frames"],
        features=features,
        raw=raw,
    )


# The placeholders of data_path / video_path per major version, with sample values.
_PATH_PLACEHOLDERS: dict[str, dict[str, dict[str, Any]]] = {
    "v3": {
        "data_path": {"chunk_index": 0, "file_index": 0},
        "video_path": {"video_key": "observation.images.front", "chunk_index": 0, "file_index": 0},
    },
    "v2": {
        "data_path": {"episode_chunk": 0, "episode_index": 0},
        "video_path": {"video_key": "observation.images.front", "episode_chunk": 0, "episode_index": 0},
    },
}


def _check_template(template: str | None, name: str, placeholders: dict[str, Any], path: Path) -> None:
    """Check that the path template `template` formats with exactly these placeholders."""
    if template is None:
        return
    try:
        template.format(**placeholders)
    except (KeyError, IndexError, ValueError, TypeError, AttributeError) as err:
        names = ", ".join("{" + p + "}" for p in placeholders)
        raise DatasetError(
            f"{path}: field {name!r} is {template!r}; expected a path template using only the "
            f"placeholders {names} ({type(err).__name__}: {err})"
        ) from None


@dataclass(frozen=True)
class EpisodeEntry:
    """Where one episode's rows and video frames are stored.

    Attributes:
        episode_index: the dataset's `episode_index` of the episode.
        length: number of frames according to the episode metadata.
        tasks: the episode's task strings.
        data_file: parquet file holding its rows (next to other episodes in v3.0).
        videos: per video feature, `(mp4 file, from_timestamp)`: the episode's frame at
            `timestamp` t is the one shown at `from_timestamp + t` in the file.
    """

    episode_index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    videos: dict[str, tuple[Path, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class DatasetLayout:
    """Everything needed to convert a dataset: its info, episodes in storage order
    (the order of their rows in `data_files`), tasks and statistics."""

    info: DatasetInfo
    episodes: list[EpisodeEntry]
    tasks: dict[int, str]
    stats: dict[str, dict[str, np.ndarray]]


def stats_from_json(raw: Any, where: str) -> dict[str, dict[str, np.ndarray]]:
    """Cast a `stats.json`-style `{feature: {stat: nested list}}` to numpy arrays."""
    if not isinstance(raw, dict):
        raise DatasetError(f"{where}: expected an object of per-feature statistics")
    out: dict[str, dict[str, np.ndarray]] = {}
    for name, stats in raw.items():
        if not isinstance(stats, dict):
            raise DatasetError(f"{where}: statistics of {name!r} must be an object, got {stats!r}")
        try:
            out[name] = {
                k: np.asarray(v, dtype=np.int64 if k == "count" else np.float64)
                for k, v in stats.items()
            }
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: statistics of {name!r} are not numeric arrays") from None
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    """Inverse of `stats_from_json` (arrays to nested lists)."""
    return {name: {k: np.asarray(v).tolist() for k, v in s.items()} for name, s in stats.items()}
