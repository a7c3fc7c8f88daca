"""Deterministic train/validation splits by episode, stratified within groups.

robomimic App. B.1: 10% of the episodes of *each* operator are held out, so the split
is drawn per filter group (e.g. `better`/`okay`/`worse`) rather than globally.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = ["make_splits"]


def make_splits(
    num_episodes: int,
    groups: Mapping[str, Sequence[int]] | None = None,
    *,
    valid_fraction: float = 0.1,
    seed: int = 0,
) -> dict[str, list[int]]:
    """Split episode indices `0..num_episodes-1` into `{"train": [...], "valid": [...]}`.

    Each group in `groups` (disjoint lists of episode indices) contributes
    `round(valid_fraction * len(group))` validation episodes (at least one when the
    group has two or more episodes); episodes in no group form one extra group. The same
    `seed` always gives the same split.
    """
    if not 0.0 <= valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    rng = np.random.default_rng(seed)
    strata: list[list[int]] = []
    seen: set[int] = set()
    for name in sorted(groups or {}):
        members = sorted(int(e) for e in groups[name] if int(e) not in seen)
        seen.update(members)
        strata.append(members)
    strata.append([e for e in range(num_episodes) if e not in seen])
    valid: list[int] = []
    for members in strata:
        n_valid = int(round(valid_fraction * len(members)))
        if valid_fraction > 0 and n_valid == 0 and len(members) >= 2:
            n_valid = 1
        if n_valid:
            valid.extend(rng.choice(members, size=n_valid, replace=False).tolist())
    valid_set = set(valid)
    return {
        "train": [e for e in range(num_episodes) if e not in valid_set],
        "valid": sorted(valid_set),
    }
