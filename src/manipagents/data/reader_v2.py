"""Layout of a LeRobot v2.1 / v2.0 dataset (one parquet and one mp4 per episode).

* `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet` (`data_path`
  in `info.json`), with `episode_chunk = episode_index // chunks_size`;
* `videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`
  (`video_path`); an episode's frame at `timestamp` t is shown at t in its file;
* `meta/episodes.jsonl` (`{"episode_index", "tasks", "length"}` per line),
  `meta/tasks.jsonl` (`{"task_index", "task"}`);
* statistics in `meta/episodes_stats.jsonl` (v2.1, per episode, aggregated here) or
  `meta/stats.json` (v2.0).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from .boundary import reading
from .episode_stats import aggregate_stats
from .errors import DatasetError
from .format import STATS_PATH, DatasetInfo, DatasetLayout, EpisodeEntry, read_json, stats_from_json
from .schema import EPISODE_LINE_SCHEMA, EPISODE_STATS_LINE_SCHEMA, TASK_LINE_SCHEMA, Schema, validate

__all__ = ["read_layout_v2", "read_jsonl"]

DEFAULT_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
DEFAULT_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
EPISODES_PATH = "meta/episodes.jsonl"
TASKS_PATH = "meta/tasks.jsonl"
EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"

log = logging.getLogger(__name__)


def read_jsonl(path: Path, schema: Schema) -> list[dict[str, Any]]:
    """Read a JSON-lines file whose lines are objects following `schema`."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    out = []
    with reading(path, "the JSON-lines file"):
        lines = path.read_bytes().decode("utf-8").split("\n")
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
        except (json.JSONDecodeError, RecursionError) as err:
            raise DatasetError(f"{path}, line {lineno}: not valid JSON: {err}") from None
        validate(item, schema, f"{path}, line {lineno}")
        out.append(item)
    return out


def read_layout_v2(info: DatasetInfo) -> DatasetLayout:
    """Read the episode metadata of a v2.x dataset and check it against `info.json`."""
    root = info.root
    items = sorted(read_jsonl(root / EPISODES_PATH, EPISODE_LINE_SCHEMA),
                   key=lambda x: x["episode_index"])
    if len(items) != info.total_episodes:
        raise DatasetError(
            f"{root / EPISODES_PATH}: lists {len(items)} episodes but meta/info.json says "
            f"total_episodes={info.total_episodes}"
        )
    ids = [item["episode_index"] for item in items]
    if len(set(ids)) != len(ids):
        dup = sorted({e for e in ids if ids.count(e) > 1})
        raise DatasetError(f"{root / EPISODES_PATH}: episode_index {dup} listed more than once")
    data_fmt = info.data_path or DEFAULT_DATA_PATH
    video_fmt = info.video_path or DEFAULT_VIDEO_PATH
    episodes = []
    for item in items:
        ep = item["episode_index"]
        where = {"episode_chunk": ep // info.chunks_size, "episode_index": ep}
        data_file = root / data_fmt.format(**where)
        if not data_file.is_file():
            raise DatasetError(f"{data_file}: data file of episode {ep} is missing")
        videos = {}
        for key in info.video_features:
            path = root / video_fmt.format(video_key=key, **where)
            if not path.is_file():
                raise DatasetError(f"{path}: video file of {key!r} for episode {ep} is missing")
            videos[key] = (path, 0.0)
        episodes.append(EpisodeEntry(ep, item["length"], tuple(item.get("tasks") or ()), data_file, videos))
    total = sum(e.length for e in episodes)
    if total != info.total_frames:
        raise DatasetError(
            f"{root / EPISODES_PATH}: episode lengths add up to {total} frames but "
            f"meta/info.json says total_frames={info.total_frames}"
        )
    tasks = {t["task_index"]: t["task"]
             for t in read_jsonl(root / TASKS_PATH, TASK_LINE_SCHEMA)}
    return DatasetLayout(info, episodes, tasks, _read_stats(root))


def _read_stats(root: Path) -> dict:
    path = root / STATS_PATH
    if path.is_file():
        raw = read_json(path)
        with reading(path, "the statistics"):
            return stats_from_json(raw, str(path))
    per_episode = root / EPISODES_STATS_PATH
    if per_episode.is_file():
        items = read_jsonl(per_episode, EPISODE_STATS_LINE_SCHEMA)
        with reading(per_episode, "the per-episode statistics"):
            return aggregate_stats(stats_from_json(i["stats"], f"{per_episode} (episode {i['episode_index']})")
                                   for i in items)
    log.warning("%s has neither meta/stats.json nor meta/episodes_stats.jsonl: no statistics", root)
    return {}
