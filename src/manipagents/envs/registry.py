"""Task names, aliases and the one table of rollout horizons (robomimic Table 5, Zhu et al., dm_control)."""

from __future__ import annotations

from manipagents.hints import suggest
from manipagents.envs.base import ManipulationEnv
from manipagents.envs.tasks import Lift, NutAssemblySquare, PickPlaceCan, Stack

__all__ = ["TASKS", "HORIZONS", "resolve_task", "default_horizon", "GYM_IDS"]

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
# The one table of rollout horizons (steps), read by `make_env` and by the trainers' evaluation.
HORIZONS: dict[str, dict[str, int]] = {
    # robomimic Table 5 (App. B): set from each dataset type's average demonstration length
    "Lift": {"ph": 400, "mh": 500, "mg": 400},
    "PickPlaceCan": {"ph": 400, "mh": 500, "mg": 400, "paired": 400},
    "NutAssemblySquare": {"ph": 400, "mh": 500},
    "Transport": {"ph": 700, "mh": 1100},
    "ToolHang": {"ph": 700},
    # Zhu et al. 2018, App. C: block-stacking episodes last 500 steps (20 Hz control, as here)
    "Stack": {"ph": 500},
    # dm_control's manipulation tasks end every episode at their 10 s time limit: 250 control
    # steps of 40 ms (longer horizons are never reached)
    "jaco/lift_brick": {"ph": 250},
    "jaco/stack_2_bricks": {"ph": 250},
}
# tasks outside the table (e.g. one of your own) use the Lift / Can row
_DEFAULT_ROW = {"ph": 400, "mh": 500, "mg": 400}
_MH_TYPES = ("mh", "better", "okay", "worse", "okay_better", "worse_better", "worse_okay")


def resolve_task(name: str) -> str:
    """Canonical task name for `name` (`"Lift"`, `"can"`, `"manipagents/Stack-v0"`...)."""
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


def _horizon_row(task: str | None) -> dict[str, int]:
    if task is None:
        return _DEFAULT_ROW
    if task.startswith("jaco/"):
        base = task.removesuffix("_features").removesuffix("_vision")
        return HORIZONS.get(base, _DEFAULT_ROW)
    try:
        task = resolve_task(task)
    except ValueError:
        pass
    return HORIZONS.get(task, _DEFAULT_ROW)


def default_horizon(task: str | None, dataset_type: str | None = None) -> int:
    """Rollout horizon of `task` for `dataset_type` from `HORIZONS`: robomimic Table 5 (MH
    datasets and their quality subsets 500, else 400 for Lift, Can and Square), Zhu et al.'s
    500-step Stack episodes, dm_control's 250-step Jaco episodes.

    Tasks outside the table (and `task=None`) use the Lift / Can row.

    Examples:
        >>> default_horizon("can", "mh"), default_horizon("Stack"), default_horizon("jaco/lift_brick_features")
        (500, 500, 250)
    """
    horizons = _horizon_row(task)
    kind = "mh" if dataset_type in _MH_TYPES else (dataset_type or "ph")
    return horizons.get(kind, horizons["ph"])
