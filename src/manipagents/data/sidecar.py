"""The `meta/manipagents.json` sidecar and LeRobot's `info.json` `splits`.

The sidecar (which LeRobot ignores) holds what LeRobot has no place for:

```python
{"splits": {"train": [0, 2, ...], "valid": [1, ...]},   # episode positions
 "filter_keys": {"better": [...], "20_percent": [...]},
 "episode_info": [{...}, ...],                           # one dict per episode
 "meta": {...}}                                          # env metadata and such
```

Episode positions are `0..E-1` in storage order. LeRobot's own `splits` in
`info.json` are `{"name": "start:end"}` ranges of `episode_index` (lists of
indices are accepted too).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .checksums import verify_checksums
from .errors import DatasetError
from .format import read_json

__all__ = ["SIDECAR_PATH", "read_sidecar", "write_sidecar", "parse_info_splits"]

SIDECAR_PATH = "meta/manipagents.json"


def read_sidecar(root: Path, num_episodes: int) -> dict[str, Any] | None:
    """The validated sidecar of `root`, or `None` when the dataset has none."""
    path = root / SIDECAR_PATH
    if not path.is_file():
        return None
    verify_checksums(root, only=[SIDECAR_PATH])
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: expected a JSON object")
    out = {
        "splits": _groups(raw.get("splits") or {}, num_episodes, path, "splits"),
        "filter_keys": _groups(raw.get("filter_keys") or {}, num_episodes, path, "filter_keys"),
        "episode_info": raw.get("episode_info") or [{} for _ in range(num_episodes)],
        "meta": raw.get("meta") or {},
    }
    info = out["episode_info"]
    if not isinstance(info, list) or len(info) != num_episodes or not all(isinstance(i, dict) for i in info):
        raise DatasetError(f"{path}: 'episode_info' must be a list of {num_episodes} objects (one per episode)")
    if not isinstance(out["meta"], dict):
        raise DatasetError(f"{path}: 'meta' must be an object")
    return out


def _groups(raw: Any, num_episodes: int, path: Path, field: str) -> dict[str, list[int]]:
    if not isinstance(raw, dict):
        raise DatasetError(f"{path}: {field!r} must be an object of episode-position lists")
    out = {}
    for name, members in raw.items():
        if not isinstance(members, list) or not all(isinstance(m, int) for m in members):
            raise DatasetError(f"{path}: {field}[{name!r}] must be a list of episode positions")
        bad = [m for m in members if not 0 <= m < num_episodes]
        if bad:
            raise DatasetError(
                f"{path}: {field}[{name!r}] holds positions {bad[:5]} outside 0..{num_episodes - 1}"
            )
        out[str(name)] = list(members)
    return out


def write_sidecar(
    root: Path,
    *,
    splits: Mapping[str, Sequence[int]],
    filter_keys: Mapping[str, Sequence[int]],
    episode_info: Sequence[Mapping[str, Any]],
    meta: Mapping[str, Any],
) -> None:
    data = {
        "splits": {k: [int(e) for e in v] for k, v in splits.items()},
        "filter_keys": {k: [int(e) for e in v] for k, v in filter_keys.items()},
        "episode_info": [dict(i) for i in episode_info],
        "meta": dict(meta),
    }
    (root / SIDECAR_PATH).write_text(json.dumps(data, indent=2, default=_jsonable))


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def parse_info_splits(raw: Any, episode_ids: Sequence[int], where: str) -> dict[str, list[int]] | None:
    """Positions of LeRobot's `info.json` splits, or `None` when they say no more than
    "every episode is in train" (so a split must be computed)."""
    if not isinstance(raw, dict) or not raw:
        return None
    position = {int(e): p for p, e in enumerate(episode_ids)}
    out: dict[str, list[int]] = {}
    for name, value in raw.items():
        if isinstance(value, str) and ":" in value:
            try:
                start, end = (int(x) for x in value.split(":"))
            except ValueError:
                raise DatasetError(f"{where}: split {name!r} is {value!r}; expected 'start:end'") from None
            members = range(start, end)
        elif isinstance(value, list) and all(isinstance(v, int) for v in value):
            members = value
        else:
            raise DatasetError(
                f"{where}: split {name!r} is {value!r}; expected 'start:end' or a list of episode indices"
            )
        out[str(name)] = sorted(position[e] for e in members if e in position)
    if set(out) == {"train"} and len(out["train"]) == len(episode_ids):
        return None
    return out
