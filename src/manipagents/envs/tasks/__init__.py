"""The MuJoCo tabletop tasks (robomimic's task suite and Zhu et al.'s block stacking)."""

from manipagents.envs.tasks.lift import Lift
from manipagents.envs.tasks.nut_assembly_square import NutAssemblySquare
from manipagents.envs.tasks.pick_place_can import PickPlaceCan
from manipagents.envs.tasks.stack import Stack

__all__ = ["Lift", "PickPlaceCan", "NutAssemblySquare", "Stack"]
