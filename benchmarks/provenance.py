"""Provenance of a benchmark run: its command, commit, library versions and the machine's load,
printed at the top of its output and, through `recorded(out)`, written with that output to a file."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from datetime import datetime, timezone
from importlib import import_module
from pathlib import Path
from typing import TextIO

ROOT = Path(__file__).resolve().parent.parent  # the repository the benchmark scripts belong to


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def _commit() -> str:
    """`commit <short sha>`, with ` plus uncommitted changes` where tracked files differ from it."""
    try:
        sha, dirty = _git("rev-parse", "--short", "HEAD"), _git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return "commit unknown"
    return f"commit {sha}{' plus uncommitted changes' if dirty else ''}"


def _version(package: str) -> str:
    try:
        return import_module(package).__version__
    except ImportError:
        return "n/a"


def load_average() -> str:
    """`os.getloadavg()` as `(1.23, 0.98, 0.75)`."""
    return "(" + ", ".join(f"{load:.2f}" for load in os.getloadavg()) + ")"


def header_lines(extra: str = "") -> list[str]:
    """The command, the time, commit and versions (and `extra`), the CPU capability and load average."""
    import torch

    script = Path(sys.argv[0]).resolve()
    script_name = script.relative_to(ROOT).as_posix() if script.is_relative_to(ROOT) else sys.argv[0]
    versions = ", ".join(f"{package} {_version(package)}" for package in ("torch", "torchrl", "tensordict", "mujoco"))
    return [
        f"# python {shlex.join([script_name, *sys.argv[1:]])}",
        f"# {datetime.now(timezone.utc):%Y-%m-%dT%H:%M:%SZ}, {_commit()}; {versions}, {os.cpu_count()} CPUs"
        + (f"; {extra}" if extra else ""),
        f"cpu capability {torch.backends.cpu.get_cpu_capability()}, load average {load_average()}",
    ]


class _Tee:
    """A stdout that also writes to `file`, flushed at every write (so that forked workers carry no
    buffered copy of it)."""

    def __init__(self, stream: TextIO, file: TextIO) -> None:
        self.stream, self.file = stream, file

    def write(self, text: str) -> int:
        self.file.write(text)
        self.file.flush()
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()

    def __getattr__(self, name: str):  # isatty, fileno, encoding, ...: the stream's
        return getattr(self.stream, name)


@contextmanager
def recorded(out: Path | None, extra: str = "") -> Iterator[None]:
    """Print the header lines, run the body, then print the load average at the end; with `out`,
    everything printed to stdout from the header on is also written to `out` (stderr is not),
    the file kept when the body raises."""
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w") if out is not None else nullcontext() as file:
        stdout = sys.stdout
        if file is not None:
            sys.stdout = _Tee(stdout, file)
        try:
            print("\n".join(header_lines(extra)), flush=True)
            yield
        except BaseException as error:
            print(f"stopped by {type(error).__name__}: {error}", flush=True)
            raise
        finally:
            print(f"load average at the end {load_average()}", flush=True)
            sys.stdout = stdout
