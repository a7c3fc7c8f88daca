"""The algorithm registry: one file per algorithm, listed here.

Each file (`bc.py`, `bc_rnn.py`, `hbc.py`, `iris.py`, `bcq.py`, `cql.py`) holds its
config dataclass, its builder and its presets, and ends with an `ALGORITHM` entry
([`Algorithm`][manipagents.trainers.parts.Algorithm]). Adding an algorithm means adding
one file and one line to `_ALGORITHMS` below.

>>> sorted(algorithm_builders())
['bc', 'bc_rnn', 'bcq', 'cql', 'gail_ppo', 'hbc', 'iris']
"""

from __future__ import annotations

from typing import Any

from manipagents.hints import suggest

from ..config import ConfigError, TrainConfig
from ..parts import Algorithm, AlgorithmParts, Builder, DataSpec, OptimizerGroup
from . import bc, bc_rnn, bcq, cql, gail_ppo, hbc, iris

__all__ = [
    "Algorithm",
    "AlgorithmParts",
    "DataSpec",
    "OptimizerGroup",
    "algorithm_builders",
    "algorithm_names",
    "algorithms",
    "build_algorithm",
    "get_algorithm",
]

_ALGORITHMS: dict[str, Algorithm] = {
    entry.name: entry
    for entry in (
        bc.ALGORITHM,
        bc_rnn.ALGORITHM,
        hbc.ALGORITHM,
        iris.ALGORITHM,
        bcq.ALGORITHM,
        cql.ALGORITHM,
        gail_ppo.ALGORITHM,
    )
}


def algorithms() -> list[Algorithm]:
    """Every registered algorithm."""
    return list(_ALGORITHMS.values())


def algorithm_names() -> list[str]:
    """The registered algorithm names, sorted."""
    return sorted(_ALGORITHMS)


def get_algorithm(name: str) -> Algorithm:
    """The registry entry of algorithm `name` (a `ConfigError` with a suggestion if there is none)."""
    try:
        return _ALGORITHMS[name]
    except KeyError:
        raise ConfigError(
            f"unknown algorithm {name!r}{suggest(name, _ALGORITHMS)}; available: {algorithm_names()}"
        ) from None


def algorithm_builders() -> dict[str, Builder]:
    """The builders by algorithm name."""
    return {name: entry.build for name, entry in _ALGORITHMS.items()}


def build_algorithm(config: TrainConfig, spec: DataSpec, source: Any = None) -> AlgorithmParts:
    """Build the parts of `config.algorithm` for data described by `spec`.

    `source` is the dataset (for algorithms that need its contents); it is None when a
    policy is rebuilt from a checkpoint.
    """
    return get_algorithm(config.algorithm).build(config, spec, source)
