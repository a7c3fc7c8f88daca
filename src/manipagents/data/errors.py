"""The one exception type raised for malformed or mismatched datasets."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["DatasetError", "suggest"]


class DatasetError(ValueError):
    """A dataset on disk (or a request against it) is not what was expected.

    The message always names the file, key or episode at fault and says what was
    expected instead.
    """


def suggest(name: str, candidates: Iterable[str]) -> str:
    """Return a ``" (did you mean ...?)"`` hint for ``name`` among ``candidates``, or ``""``."""
    close = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=3, cutoff=0.5)
    return f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
