"""Mapping between LeRobot feature names and nested TensorDict keys.

`observation.state` ↔ `("observation", "state")`; `next.reward` ↔
`("next", "reward")`. Single-part names stay plain strings (`"action"`).
"""

from __future__ import annotations

from tensordict.utils import unravel_key

__all__ = ["feature_to_key", "key_to_feature", "key_tuple", "NestedKey"]

NestedKey = str | tuple[str, ...]


def feature_to_key(name: str) -> NestedKey:
    """Split a dotted LeRobot feature name into a TensorDict key."""
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts


def key_to_feature(key: NestedKey) -> str:
    """Join a TensorDict key back into a dotted LeRobot feature name."""
    return key if isinstance(key, str) else ".".join(key)


def key_tuple(key: NestedKey) -> tuple[str, ...]:
    """A key as a flat tuple of strings: `"action"` → `("action",)`, `("a", ("b", "c"))` → `("a", "b", "c")`."""
    key = unravel_key(key)
    return (key,) if isinstance(key, str) else tuple(key)
