"""Layout of a LeRobot v3.0 dataset (what lerobot >= 0.4 writes).

* `data/chunk-XXX/file-XXX.parquet`: the rows of several consecutive episodes;
* `meta/episodes/chunk-XXX/file-XXX.parquet`: one row per episode with its
  `length`, `tasks`, `data/chunk_index`, `data/file_index`,
  `dataset_from_index`/`dataset_to_index` and, per video feature `k`,
  `videos/k/chunk_index`, `videos/k/file_index` and `videos/k/from_timestamp`;
* `meta/tasks.parquet` (task strings, as the pandas index, and `task_index`);
* `meta/stats.json`; `videos/k/chunk-XXX/file-XXX.mp4`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .boundary import reading
from .errors import DatasetError
from .format import STATS_PATH, DatasetInfo, DatasetLayout, EpisodeEntry, read_json, stats_from_json
from .schema import NON_NEGATIVE_INT, NON_NEGATIVE_NUMBER, STRING_LIST, Field, Schema, nullable, validate

__all__ = ["read_layout_v3", "read_tasks_parquet"]

DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_DIR = "meta/episodes"
TASKS_PATH = "meta/tasks.parquet"

log = logging.getLogger(__name__)


def read_layout_v3(info: DatasetInfo) -> DatasetLayout:
    """Read the episode metadata of a v3.0 dataset and check it against `info.json`."""
    root = info.root
    schema = {c: Field(NON_NEGATIVE_INT) for c in _EPISODE_COLUMNS}
    for key in info.video_features:
        schema[f"videos/{key}/chunk_index"] = schema[f"videos/{key}/file_index"] = Field(NON_NEGATIVE_INT)
        schema[f"videos/{key}/from_timestamp"] = Field(NON_NEGATIVE_NUMBER)
    schema["tasks"] = Field(nullable(STRING_LIST), required=False)
    table = _read_episode_tables(root, schema)
    rows = {c: table.column(c).to_pylist() for c in table.column_names}
    rows.setdefault("tasks", [()] * table.num_rows)
    num = table.num_rows
    if num != info.total_episodes:
        raise DatasetError(
            f"{root / EPISODES_DIR}: holds {num} episodes but meta/info.json says "
            f"total_episodes={info.total_episodes}"
        )
    ids = rows["episode_index"]
    if len(set(ids)) != len(ids):
        dup = sorted({e for e in ids if ids.count(e) > 1})
        raise DatasetError(f"{root / EPISODES_DIR}: episode_index {dup} listed more than once")
    data_fmt = info.data_path or DEFAULT_DATA_PATH
    video_fmt = info.video_path or DEFAULT_VIDEO_PATH
    episodes = []
    for i in range(num):
        ep = ids[i]
        length = rows["length"][i]
        span = rows["dataset_to_index"][i] - rows["dataset_from_index"][i]
        if length != span:
            raise DatasetError(
                f"{root / EPISODES_DIR}: episode {ep} has length {length} but its rows "
                f"dataset_from_index..dataset_to_index span {span} frames"
            )
        data_file = root / data_fmt.format(
            chunk_index=rows["data/chunk_index"][i], file_index=rows["data/file_index"][i]
        )
        videos = {}
        for key in info.video_features:
            path = root / video_fmt.format(
                video_key=key,
                chunk_index=rows[f"videos/{key}/chunk_index"][i],
                file_index=rows[f"videos/{key}/file_index"][i],
            )
            videos[key] = (path, float(rows[f"videos/{key}/from_timestamp"][i]))
        episodes.append(EpisodeEntry(ep, int(length), tuple(rows["tasks"][i] or ()), data_file, videos))
    _check_files(episodes, info)
    file_order = {p: k for k, p in enumerate(sorted({e.data_file for e in episodes}))}
    start = dict(zip(ids, rows["dataset_from_index"], strict=True))
    episodes.sort(key=lambda e: (file_order[e.data_file], start[e.episode_index]))
    return DatasetLayout(info, episodes, read_tasks_parquet(root / TASKS_PATH), _read_stats(root))


_EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index",
                    "dataset_from_index", "dataset_to_index")


def _read_episode_tables(root: Path, schema: Schema) -> pa.Table:
    """The episode metadata tables, with the columns of `schema`, checked row by row."""
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise DatasetError(
            f"{root / EPISODES_DIR}: no episode metadata; expected "
            "meta/episodes/chunk-XXX/file-XXX.parquet files (LeRobot format v3.0)"
        )
    columns = [c for c, f in schema.items() if f.required]
    tables = []
    for path in files:
        with reading(path, "the episode metadata"):
            names = pq.read_schema(path).names
            missing = [c for c in columns if c not in names]
            if missing:
                raise DatasetError(f"{path}: episode metadata lacks column(s) {missing}")
            table = pq.read_table(path, columns=[c for c in schema if c in names])
            for i, row in enumerate(table.to_pylist()):
                validate(row, schema, f"{path}, row {i}")
        tables.append(table)
    with reading(root / EPISODES_DIR, "the episode metadata files together"):
        return pa.concat_tables(tables, promote_options="permissive")


def _check_files(episodes: list[EpisodeEntry], info: DatasetInfo) -> None:
    for path in {e.data_file for e in episodes}:
        if not path.is_file():
            eps = [e.episode_index for e in episodes if e.data_file == path]
            raise DatasetError(f"{path}: data file of episode(s) {eps[:10]} is missing")
    for key in info.video_features:
        for path in {e.videos[key][0] for e in episodes}:
            if not path.is_file():
                eps = [e.episode_index for e in episodes if e.videos[key][0] == path]
                raise DatasetError(f"{path}: video file of {key!r} for episode(s) {eps[:10]} is missing")
    total = sum(e.length for e in episodes)
    if total != info.total_frames:
        raise DatasetError(
            f"{info.root}: episode lengths add up to {total} frames but meta/info.json says "
            f"total_frames={info.total_frames}"
        )


def read_tasks_parquet(path: Path) -> dict[int, str]:
    """`task_index -> task` from `meta/tasks.parquet` (task strings in the pandas index)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing; expected the task table of a v3.0 dataset")
    with reading(path, "the task table"):
        return _tasks(pq.read_table(path), path)


def _tasks(table: pa.Table, path: Path) -> dict[int, str]:
    names = table.column_names
    if "task_index" not in names:
        raise DatasetError(f"{path}: no 'task_index' column (columns: {names})")
    column = "task" if "task" in names else None
    if column is None and table.schema.metadata and b"pandas" in table.schema.metadata:
        index = json.loads(table.schema.metadata[b"pandas"]).get("index_columns", [])
        column = next((c for c in index if isinstance(c, str) and c in names), None)
    if column is None:
        column = next((n for n in names if pa.types.is_string(table.schema.field(n).type)
                       or pa.types.is_large_string(table.schema.field(n).type)), None)
    if column is None:
        raise DatasetError(f"{path}: no task string column (columns: {names})")
    indices = table.column("task_index").to_pylist()
    return {int(i): str(t) for i, t in zip(indices, table.column(column).to_pylist(), strict=True)}


def _read_stats(root: Path) -> dict[str, dict[str, np.ndarray]]:
    path = root / STATS_PATH
    if not path.is_file():
        log.warning("%s is missing: the dataset has no statistics", path)
        return {}
    raw = read_json(path)
    with reading(path, "the statistics"):
        return stats_from_json(raw, str(path))
