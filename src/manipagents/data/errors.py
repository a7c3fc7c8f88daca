"""The one exception type raised for malformed or mismatched datasets (and the hint its messages use)."""

from __future__ import annotations

from manipagents.hints import suggest

__all__ = ["DatasetError", "suggest"]


class DatasetError(ValueError):
    """A dataset on disk (or a request against it) is not what was expected.

    The message always names the file, key or episode at fault and says what was
    expected instead.
    """
