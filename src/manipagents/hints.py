"""Did-you-mean hints for error messages, shared by every layer of the library."""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["suggest"]


def suggest(name: str, candidates: Iterable[str]) -> str:
    """A `" (did you mean ...?)"` hint for `name` among `candidates`, or `""`.

    Examples:
        >>> suggest("Lfit", ["Lift", "Stack"])
        " (did you mean 'Lift'?)"
        >>> suggest("xyz", ["Lift"])
        ''
    """
    close = difflib.get_close_matches(str(name), [str(c) for c in candidates], n=3, cutoff=0.5)
    return f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
