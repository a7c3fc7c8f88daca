"""`meta/checksums.json`: the SHA-256 of every file of a dataset, recorded by its writer.

Nothing in the LeRobot format protects values against a damaged file: a flipped byte
inside a snappy-compressed parquet page or an mp4 frame often decodes without error to
different numbers, and parquet page checksums are off by default (the reader verifies
them where a file has them). So `LeRobotWriter` records the digest of every file it
writes, and `load_lerobot` verifies them before converting (and the sidecar's on every
open): a dataset that carries this file either loads with exactly the values written or
raises `DatasetError` naming the damaged file. LeRobot ignores the file.
`write_checksums` records it for any dataset (e.g. after checking a download, or after
an intended edit).

>>> import pathlib, tempfile
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> (root / "meta").mkdir()
>>> _ = (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "lift"}\\n')
>>> _ = write_checksums(root)
>>> verify_checksums(root)
True
>>> _ = (root / "meta" / "tasks.jsonl").write_text('{"task_index": 0, "task": "lifT"}\\n')
>>> verify_checksums(root)
Traceback (most recent call last):
...
manipagents.data.errors.DatasetError: ...tasks.jsonl: its SHA-256 differs from the one recorded in ...
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable
from pathlib import Path

from .boundary import reading
from .errors import DatasetError
from .schema import Field, Kind, STRING, validate

__all__ = ["CHECKSUMS_PATH", "DATASET_DIRS", "dataset_files", "file_digest", "write_checksums", "verify_checksums"]

CHECKSUMS_PATH = "meta/checksums.json"
DATASET_DIRS = ("meta", "data", "videos", "images")
_ALGORITHM = "sha256"
_HEX = re.compile(r"[0-9a-f]{64}")
_SCHEMA = {
    "algorithm": Field(Kind(f"{_ALGORITHM!r}", lambda v: v == _ALGORITHM)),
    "files": Field(
        Kind("an object of relative path -> 64 hex digits",
             lambda v: isinstance(v, dict) and all(STRING.accepts(d) and _HEX.fullmatch(d) for d in v.values()))
    ),
}


def dataset_files(root: Path) -> list[Path]:
    """The files of the dataset `root` (under meta/, data/, videos/, images/; hidden ones
    left out), sorted."""
    files = []
    for top in DATASET_DIRS:
        for dirpath, dirnames, filenames in os.walk(root / top):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            files += [Path(dirpath) / f for f in filenames if not f.startswith(".")]
    return sorted(files)


def file_digest(path: Path) -> str:
    """The SHA-256 of the file `path`, as 64 hex digits."""
    h = hashlib.sha256()
    with reading(path, "the file"), open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checksums(root: str | Path) -> Path:
    """Record the digest of every file of the dataset `root` in `meta/checksums.json`."""
    root = Path(root)
    files = {p.relative_to(root).as_posix(): file_digest(p) for p in dataset_files(root)}
    files.pop(CHECKSUMS_PATH, None)
    path = root / CHECKSUMS_PATH
    path.write_text(json.dumps({"algorithm": _ALGORITHM, "files": files}, indent=1))
    return path


def verify_checksums(root: str | Path, only: Iterable[str] | None = None) -> bool:
    """Check the files of `root` against `meta/checksums.json` (just those in `only`, a
    collection of relative paths, when given).

    Returns False when the dataset records no checksums, True when every listed file
    matches. Raises `DatasetError` naming a listed file that is missing or differs.
    """
    root = Path(root)
    path = root / CHECKSUMS_PATH
    if not path.is_file():
        return False
    with reading(path, "the recorded checksums"):
        raw = json.loads(path.read_bytes().decode("utf-8"))
    validate(raw, _SCHEMA, str(path))
    wanted = None if only is None else set(only)
    for rel, digest in raw["files"].items():
        if wanted is not None and rel not in wanted:
            continue
        file = root / rel
        if not file.is_file():
            raise DatasetError(f"{file}: listed in {path} but missing")
        if file_digest(file) != digest:
            raise DatasetError(
                f"{file}: its SHA-256 differs from the one recorded in {path}: the file is damaged "
                "(a download cut short, a disk error) or was changed after the dataset was written; "
                "restore it, or if the change was intended record the new content with "
                "manipagents.data.write_checksums(root)"
            )
    return True
