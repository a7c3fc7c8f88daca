"""Named configurations from the papers' hyperparameter tables: the machinery every algorithm's presets use.

Preset names are `<algorithm>/<obs_mode>/<dataset_type>`: `bc/low_dim/ph` is robomimic
Table 6's PH column, `bc_rnn/image/mh` Table 9's MH column, and so on. Every preset
starts from the protocol of App. B.2 for its observation mode (low-dim: N=2000 epochs of
M=100 steps, evaluation every E=50 epochs; image: N=600, M=500, E=20; R=50 rollouts,
horizons from Table 5) and applies its table's column. Each algorithm's file declares
its presets (`Algorithm.presets`); this module looks them up.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterable
from typing import Any

from manipagents.hints import suggest

from .config import ConfigError, EvalConfig, ObservationConfig, TrainConfig, TrainingConfig

__all__ = [
    "DATASET_TYPES",
    "OBS_MODES",
    "get_preset",
    "preset_config",
    "preset_names",
    "protocol",
    "rollout_horizon",
    "table_presets",
]

DATASET_TYPES = ("ph", "mh", "mg")
OBS_MODES = ("low_dim", "image")


def protocol(obs_mode: str) -> tuple[TrainingConfig, EvalConfig]:
    """The training/evaluation protocol of App. B.2 for `obs_mode`."""
    if obs_mode == "image":
        return TrainingConfig(num_epochs=600, steps_per_epoch=500), EvalConfig(every_epochs=20, rollouts=50)
    return TrainingConfig(num_epochs=2000, steps_per_epoch=100), EvalConfig(every_epochs=50, rollouts=50)


def preset_config(algorithm: str, obs_mode: str, dataset_type: str, algo: Any, **train_overrides: Any) -> TrainConfig:
    """A run of `algorithm` with section `algo` under the protocol of `obs_mode` (MG datasets unsplit, App. B.2)."""
    train, evaluation = protocol(obs_mode)
    if dataset_type == "mg":  # App. B.2: MG datasets are not split
        train_overrides = {"train_split": None, "valid_split": None, **train_overrides}
    observation = ObservationConfig(num_keypoints=64 if obs_mode == "image" else 32)
    return TrainConfig(
        algorithm=algorithm,
        obs_mode=obs_mode,
        dataset_type=dataset_type,
        observation=observation,
        train=dataclasses.replace(train, **train_overrides),
        eval=evaluation,
        algo=algo,
    )


def table_presets(
    algorithm: str,
    column: Callable[[str, str], TrainConfig],
    obs_modes: Iterable[str] = OBS_MODES,
    dataset_types: Iterable[str] = DATASET_TYPES,
) -> dict[str, Callable[[], TrainConfig]]:
    """`"<algorithm>/<obs_mode>/<dataset_type>"` → `column(obs_mode, dataset_type)` for every pair."""
    return {
        f"{algorithm}/{obs_mode}/{dataset_type}": functools.partial(column, obs_mode, dataset_type)
        for obs_mode in obs_modes
        for dataset_type in dataset_types
    }


def _presets() -> dict[str, Callable[[], TrainConfig]]:
    from .algorithms import algorithms

    return {name: factory for algorithm in algorithms() for name, factory in algorithm.presets.items()}


def preset_names() -> list[str]:
    """All preset names, sorted."""
    return sorted(_presets())


def get_preset(name: str) -> TrainConfig:
    """A fresh copy of preset `name`."""
    presets = _presets()
    try:
        factory = presets[name]
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}{suggest(name, presets)}; available: {sorted(presets)}") from None
    return factory()


def rollout_horizon(env: str | None, dataset_type: str) -> int:
    """Evaluation rollout length for `env` and `dataset_type`: the environments' horizon table
    ([`default_horizon`][manipagents.envs.default_horizon]; robomimic Table 5 and the tasks' own
    episode lengths). Tasks outside the table use the Lift/Can row."""
    from manipagents.envs.registry import default_horizon

    return default_horizon(env, dataset_type)
