"""Scripted demonstrators with operator profiles (robomimic App. B.1's operator qualities).

>>> from manipagents.envs import Lift
>>> from manipagents.envs.demonstrators import make_demonstrator
>>> env = Lift()
>>> obs, info = env.reset(seed=0)
>>> operator = make_demonstrator("Lift", "ph", seed=0)
>>> operator.reset(obs)
>>> for _ in range(200):
...     obs, reward, terminated, truncated, info = env.step(operator.act(obs))
...     if terminated:
...         break
>>> info["success"]
True
"""

from __future__ import annotations

from manipagents.envs.demonstrators.operator import ScriptedOperator
from manipagents.envs.demonstrators.profiles import (
    PROFILES,
    QUALITIES,
    OperatorProfile,
    get_profile,
    mg_profile,
    operator_style,
)
from manipagents.envs.demonstrators.scripts import SCRIPTS
from manipagents.envs.registry import resolve_task

__all__ = [
    "make_demonstrator",
    "ScriptedOperator",
    "OperatorProfile",
    "PROFILES",
    "QUALITIES",
    "get_profile",
    "mg_profile",
    "operator_style",
]


def make_demonstrator(
    task: str, profile: str | OperatorProfile = "ph", seed: int | None = None, *, operator: int | None = None
) -> ScriptedOperator:
    """A scripted operator for `task` (`"Lift"`, `"can"`, ..., or `"jaco/lift_brick"`).

    Args:
        task: task name.
        profile: `"ph"`, `"better"`, `"okay"`, `"worse"`, `"toss"` or an
            `OperatorProfile` (e.g. `mg_profile`).
        seed: seed of the operator's randomness.
        operator: index of an individual operator of that quality
            (`operator_style`); `None` uses the profile as is.

    The result has `reset(obs)`, `act(obs) -> np.ndarray` (7-D float32 actions) and a
    `done` flag; it reads the low-dim observation dict (`object` included).
    """
    if task.startswith("jaco/"):
        from manipagents.envs.jaco import JacoDemonstrator

        return JacoDemonstrator(task, get_profile(profile), seed)
    resolved = get_profile(profile)
    if operator is not None:
        resolved = operator_style(resolved, operator)
    return ScriptedOperator(SCRIPTS[resolve_task(task)](), resolved, seed)
