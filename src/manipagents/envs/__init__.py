"""Simulated manipulation tasks, scripted demonstrators and dataset collection.

* MuJoCo tabletop tasks modelled on robomimic's suite (`Lift`,
  `PickPlaceCan`, `NutAssemblySquare`) and Zhu et al.'s block stacking
  (`Stack`), registered with gymnasium as `manipagents/<Task>-v0`;
* `make_env`: the same tasks (and dm_control's Jaco tasks, `"jaco/<task>"`) as
  TorchRL environments with our nested observation keys;
* `DemoCurriculumReset`: demonstration states clustered by task stage, to start episodes
  from (Zhu et al.'s reset curriculum);
* `make_demonstrator`: scripted operators of
  controllable quality; `collect_dataset` writes their
  demonstrations as LeRobot datasets.

Importing this package selects MuJoCo's EGL backend for offscreen rendering when
`MUJOCO_GL` is unset and there is no display (this must happen before `mujoco` is
first imported; the tasks also switch to EGL by themselves when they first render
headless).
"""

import os
import sys

if "mujoco" not in sys.modules and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium  # noqa: E402

from manipagents.envs.base import ManipulationEnv  # noqa: E402
from manipagents.envs.curriculum import DemoCurriculumReset  # noqa: E402
from manipagents.envs.registry import GYM_IDS, TASKS, default_horizon, resolve_task  # noqa: E402
from manipagents.envs.tasks import Lift, NutAssemblySquare, PickPlaceCan, Stack  # noqa: E402
from manipagents.envs.torchrl_env import (  # noqa: E402
    ManipulationTorchEnv,
    can_render_offscreen,
    make_env,
    reset_to_state,
)

__all__ = [
    "ManipulationEnv",
    "Lift",
    "PickPlaceCan",
    "NutAssemblySquare",
    "Stack",
    "TASKS",
    "GYM_IDS",
    "resolve_task",
    "default_horizon",
    "can_render_offscreen",
    "make_env",
    "reset_to_state",
    "ManipulationTorchEnv",
    "DemoCurriculumReset",
]

for _name, _cls in TASKS.items():
    if GYM_IDS[_name] not in gymnasium.registry:
        gymnasium.register(
            id=GYM_IDS[_name],
            entry_point=f"{_cls.__module__}:{_cls.__name__}",
            max_episode_steps=_cls.default_horizon,
        )
