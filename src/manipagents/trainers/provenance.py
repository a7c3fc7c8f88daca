"""Run provenance: `run.json`, the record of what produced a run's numbers.

Every training run writes `run.json` into its run folder when it starts and completes
it when it ends. The record holds what is needed to reproduce and trust a score:

- `command`: the command line (`sys.argv`) and the working directory;
- `config`: the resolved config (every preset value and override applied);
- `dataset`: its path, the recipe that generated it (`profile`) and the recipe's version
  (`recipe_version`, see `manipagents.envs.collect.RECIPE_VERSIONS`), read from the
  dataset's `meta/manipagents.json` (`None` for datasets our collectors did not write),
  and the SHA-256 of its `meta/checksums.json` (which pins every file's content);
- `code`: the git commit of the library's checkout and whether its tree was dirty (with
  the changed paths), `None` outside a git checkout;
- `versions` of Python, manipagents, torch, torchrl, tensordict;
- `machine`: the CPU capability torch dispatches to, core count, load average, threads;
- `started` / `ended` (ISO 8601, UTC) and `resumed` (one entry per `resume`);
- `scores`: every evaluation (success rate, return, length, rollouts per epoch), the
  validation losses and the epoch each selection criterion picked (`PolicySelection`).

>>> import tempfile
>>> from manipagents.trainers import apply_overrides, get_preset
>>> folder = Path(tempfile.mkdtemp())
>>> config = apply_overrides(get_preset("bc/low_dim/ph"), ["dataset=data/lift_ph"])
>>> record = start_run_record(folder, config)
>>> record["config"]["algorithm"], record["ended"], record["scores"]
('bc', None, None)
>>> sorted(finish_run_record(folder, PolicySelection())["scores"])
['evaluations', 'selected', 'valid_losses']
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
import re
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from manipagents.trainers.config import TrainConfig, config_to_dict
from manipagents.trainers.selection import PolicySelection

__all__ = [
    "RUN_RECORD",
    "RECORD_FIELDS",
    "start_run_record",
    "finish_run_record",
    "read_run_record",
    "git_state",
    "machine_state",
    "dataset_digest",
    "library_versions",
    "portable_record",
]

RUN_RECORD = "run.json"
RECORD_FIELDS = ("command", "config", "dataset", "code", "versions", "machine", "started", "ended", "resumed", "scores")
GIT_TIMEOUT_S = 5.0
MAX_CHANGED_PATHS = 100
# the simulator and numpy decide a run's random stream as much as torch does
_PACKAGES = ("manipagents", "torch", "torchrl", "tensordict", "mujoco", "numpy", "gymnasium")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        done = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=False
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout if done.returncode == 0 else None


def git_state(path: str | Path | None = None) -> dict[str, Any] | None:
    """`{"commit", "dirty", "changed", "diff_sha256"}` of the git checkout holding `path`
    (default: this library's source): `changed` lists the paths `git status --porcelain`
    reports, `diff_sha256` hashes `git diff HEAD` (tracked changes). `None` outside a
    checkout, without git, or when git takes longer than `GIT_TIMEOUT_S`."""
    cwd = Path(path) if path is not None else Path(__file__).resolve().parent
    commit = _git(["rev-parse", "HEAD"], cwd)
    status = _git(["status", "--porcelain"], cwd) if commit is not None else None
    diff = _git(["diff", "HEAD"], cwd) if status is not None else None
    if commit is None or status is None or diff is None:
        return None
    changed = [line[3:] for line in status.splitlines() if line.strip()]
    return {
        "commit": commit.strip(),
        "dirty": bool(changed),
        "changed": changed[:MAX_CHANGED_PATHS],
        "diff_sha256": hashlib.sha256(diff.encode()).hexdigest(),
    }


def machine_state() -> dict[str, Any]:
    """The CPU capability torch dispatches to (`AVX2`, `AVX512`, ...), cores, load, threads."""
    return {
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "processor": platform.machine(),
    }


def library_versions() -> dict[str, str | None]:
    """Python's and the installed versions of the packages a run's numbers depend on (`None`: not installed)."""

    def version(name: str) -> str | None:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {"python": platform.python_version(), **{name: version(name) for name in _PACKAGES}}


def dataset_digest(root: str | Path | None) -> str | None:
    """The SHA-256 of the dataset's `meta/checksums.json`, which pins every file's content
    (`None` without a dataset or without that file)."""
    checksums = Path(root) / "meta" / "checksums.json" if root is not None else None
    return hashlib.sha256(checksums.read_bytes()).hexdigest() if checksums and checksums.is_file() else None


def _dataset(config: TrainConfig, source: Any) -> dict[str, Any]:
    meta = getattr(source, "meta", None) or {}
    root = getattr(source, "root", None) or config.dataset
    return {
        "path": None if root is None else str(root),
        "profile": meta.get("profile"),
        "recipe_version": meta.get("recipe_version"),
        "seed": meta.get("seed"),
        "action_dropping": meta.get("action_dropping"),
        "checksums_sha256": dataset_digest(root),
    }


def _write(folder: Path, record: dict[str, Any]) -> None:
    path = folder / RUN_RECORD
    partial = path.with_suffix(".json.partial")
    partial.write_text(json.dumps(record, indent=1) + "\n")
    partial.replace(path)  # readers never see half a record


def start_run_record(folder: str | Path, config: TrainConfig, source: Any = None, *, resumed: bool = False) -> dict[str, Any]:
    """Write `folder/run.json` for a run that starts now (its `ended` and `scores` are `None`).

    With `resumed=True` the existing record is kept and the resume (time, command, code)
    is appended to its `resumed` list.
    """
    folder = Path(folder)
    command = {"argv": list(sys.argv), "cwd": os.getcwd()}
    if resumed and (folder / RUN_RECORD).is_file():
        record = read_run_record(folder)
        record["resumed"].append({"time": _now(), "command": command, "code": git_state(), "machine": machine_state()})
        record["ended"] = record["scores"] = None
    else:
        record = {
            "command": command,
            "config": config_to_dict(config),
            "dataset": _dataset(config, source),
            "code": git_state(),
            "versions": library_versions(),
            "machine": machine_state(),
            "started": _now(),
            "ended": None,
            "resumed": [],
            "scores": None,
        }
    _write(folder, record)
    return record


def finish_run_record(folder: str | Path, selection: PolicySelection) -> dict[str, Any]:
    """Complete `folder/run.json` with the end time and the run's scores."""
    folder = Path(folder)
    record = read_run_record(folder)
    state = selection.state_dict()
    record["ended"] = _now()
    record["scores"] = {
        "evaluations": {str(epoch): result for epoch, result in sorted(state["evaluations"].items())},
        "valid_losses": {str(epoch): loss for epoch, loss in sorted(state["valid_losses"].items())},
        "selected": selection.epochs(),
    }
    _write(folder, record)
    return record


def read_run_record(folder: str | Path) -> dict[str, Any]:
    """The record in `folder/run.json` (or the file itself); raises `ValueError` naming
    the file when it is missing, not JSON, or lacks one of `RECORD_FIELDS`."""
    path = Path(folder)
    path = path if path.suffix == ".json" else path / RUN_RECORD
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable run record ({error})") from error
    missing = [field for field in RECORD_FIELDS if not isinstance(record, dict) or field not in record]
    if missing:
        raise ValueError(f"{path}: run record lacks {', '.join(missing)} (expected the fields {', '.join(RECORD_FIELDS)})")
    return record


def portable_record(record: Any, root: str | Path) -> Any:
    """`record` (any JSON value) with this machine's folders in its strings replaced by names
    that hold on every machine, for records committed beside a project: `root` (e.g. the
    repository) becomes `.`, the dataset cache `$MANIPAGENTS_CACHE`, the home folder `~`.

    >>> portable_record({"cwd": "/home/me/repo", "out": ["/home/me/repo/runs/a"]}, "/home/me/repo")
    {'cwd': '.', 'out': ['./runs/a']}
    """
    from manipagents.data.cache import resolve_cache_dir

    folders = ((Path(root).resolve(), "."), (resolve_cache_dir(None), "$MANIPAGENTS_CACHE"), (Path.home(), "~"))
    # a folder's name where it starts a path: at the string's start or after a space or `=`
    patterns = [(re.compile(rf"(^|(?<=[\s=])){re.escape(str(folder))}(?=/|$|\s)"), name) for folder, name in folders]

    def portable(value: Any) -> Any:
        if isinstance(value, str):
            for pattern, name in patterns:
                value = pattern.sub(lambda _, name=name: name, value)
            return value
        if isinstance(value, dict):
            return {key: portable(item) for key, item in value.items()}
        if isinstance(value, list):
            return [portable(item) for item in value]
        return value

    return portable(record)
