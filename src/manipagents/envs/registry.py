"""Task names, aliases and default horizons (robomimic App. B, Table 5)."""

from __future__ import annotations

from manipagents.data.errors import suggest
from manipagents.envs.base import ManipulationEnv
from manipagents.envs.tasks import Lift, NutAssemblySquare, PickPlaceCan, Stack

__all__ = ["TASKS", "resolve_task", "default_horizon", "GYM_IDS"]

TASKS: dict[str, type[ManipulationEnv]] = {
    "Lift": Lift,
    "PickPlaceCan": PickPlaceCan,
    "NutAssemblySquare": NutAssemblySquare,
    "Stack": Stack,
}
_ALIASES = {
    "lift": "Lift",
    "can": "PickPlaceCan",
    "pickplacecan": "PickPlaceCan",
    "square": "NutAssemblySquare",
    "nutassemblysquare": "NutAssemblySquare",
    "stack": "Stack",
}
GYM_IDS = {name: f"manipagents/{name}-v0" for name in TASKS}
# Table 5: evaluation horizon per dataset type. Stack is not in robomimic; it uses the
# 500-step episodes of Zhu et al.'s block stacking.
_HORIZONS = {
    "Lift": {"ph": 400, "mh": 500, "mg": 400},
    "PickPlaceCan": {"ph": 400, "mh": 500, "mg": 400, "paired": 400},
    "NutAssemblySquare": {"ph": 400, "mh": 500},
    "Stack": {"ph": 500, "mh": 500, "mg": 500},
}
_MH_TYPES = ("mh", "better", "okay", "worse", "okay_better", "worse_better", "worse_okay")


def resolve_task(name: str) -> str:
    """Canonical task name for ``name`` (``"Lift"``, ``"can"``, ``"manipagents/Stack-v0"``...)."""
    if name in TASKS:
        return name
    key = name.removeprefix("manipagents/").removesuffix("-v0")
    key = _ALIASES.get(key.lower().replace("_", ""), key)
    if key in TASKS:
        return key
    raise ValueError(
        f"unknown task {name!r}; expected one of {sorted(TASKS)} (or aliases "
        f"{sorted(_ALIASES)}, or 'jaco/<dm_control manipulation task>')"
        + suggest(name, [*TASKS, *_ALIASES])
    )


def default_horizon(task: str, dataset_type: str | None = None) -> int:
    """Evaluation horizon of robomimic Table 5: MH datasets (and their subsets) 500, else 400."""
    horizons = _HORIZONS[resolve_task(task)]
    kind = "mh" if dataset_type in _MH_TYPES else (dataset_type or "ph")
    return horizons.get(kind, horizons["ph"])
