"""The error boundary around everything read from a dataset's files.

Corrupt files fail in many ways deep inside the libraries that read them: pyarrow
raises `OSError` ("Corrupt snappy compressed data", "Couldn't deserialize thrift"),
text files raise `UnicodeDecodeError`, PyAV raises its own errors or `UnicodeDecodeError`
on damaged metadata. Every read of a dataset file happens inside `reading`, which turns
any such exception into a `DatasetError` naming the file (the original exception stays
attached as its cause).

>>> from pathlib import Path
>>> try:
...     with reading(Path("meta/tasks.jsonl"), "the task list"):
...         b"\\xff".decode("utf-8")
... except DatasetError as err:
...     print(str(err).split(" (")[0])
meta/tasks.jsonl: cannot read the task list
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import DatasetError

__all__ = ["reading"]


@contextmanager
def reading(path: Path | str, what: str) -> Iterator[None]:
    """Raise any exception of the body as a `DatasetError` naming `path` and `what` was read.

    A `DatasetError` raised inside (already naming its file) passes through unchanged.
    """
    try:
        yield
    except DatasetError:
        raise
    except Exception as err:
        raise DatasetError(
            f"{path}: cannot read {what} ({type(err).__name__}: {err}); the file is damaged or "
            "not in the LeRobot format"
        ) from err
