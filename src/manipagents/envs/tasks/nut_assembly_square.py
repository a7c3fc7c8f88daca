"""NutAssemblySquare: put the square nut on the square peg (robomimic App. E.1)."""

from __future__ import annotations

import numpy as np

from manipagents.envs.base import ManipulationEnv
from manipagents.envs.rewards import PLACE_STAGES
from manipagents.envs.tasks.pick_place_can import pose_object_obs

__all__ = ["NutAssemblySquare"]


class NutAssemblySquare(ManipulationEnv):
    """Grasp the square nut by its handle and fit it over the square peg.

    The nut is a square ring (5 cm hole, 2 cm thick) with a 6 cm handle; the peg is a
    2.5 cm x 2.5 cm x 10 cm post at `(0.23, 0.10)`. Initial state: nut centre uniform in
    `x in [-0.115, -0.11], y in [0.11, 0.225]` with a uniformly random rotation about z
    (robosuite's ranges). Success (robosuite's `on_peg`): the ring centre within 3 cm
    of the peg axis in x and y and below 5 cm above the table, i.e. around the peg.
    `object` (14-D, ring-centre pose): see
    `pose_object_obs`. Stages: reach (grip
    site within 3 cm of the handle centre, 0.125), lift (nut 4 cm above the table, 0.25),
    place (success, 1.0).
    """

    xml_file = "nut_assembly_square.xml"
    stages = PLACE_STAGES
    object_dim = 14
    task_description = "put the square nut on the square peg"
    nut_half_height = 0.01
    peg_position = (0.23, 0.10)
    peg_height = 0.1
    handle_offset = 0.07
    x_range = (-0.115, -0.11)
    y_range = (0.11, 0.225)
    place_tolerance = 0.03
    place_height = 0.05
    lift_height = 0.04
    reach_distance = 0.03

    def _setup(self) -> None:
        self._nut = self.model.body("nut").id
        self._nut_qpos = self._free_joint_qpos("nut_free")
        self._handle_site = self.model.site("nut_handle").id

    def _randomize(self, rng: np.random.Generator) -> None:
        x = rng.uniform(*self.x_range)
        y = rng.uniform(*self.y_range)
        self._set_free_pose(
            self._nut_qpos, (x, y, self.table_height + self.nut_half_height), rng.uniform(-np.pi, np.pi)
        )

    def _object_obs(self) -> np.ndarray:
        d = self.data
        return pose_object_obs(
            d.xpos[self._nut], d.xquat[self._nut], d.site_xpos[self._eef_site], d.xquat[self._hand]
        )

    def _stage_conditions(self) -> list[bool]:
        d = self.data
        pos = d.xpos[self._nut]
        height = pos[2] - self.table_height
        handle = d.site_xpos[self._handle_site]
        reached = np.linalg.norm(d.site_xpos[self._eef_site] - handle) < self.reach_distance
        lifted = height - self.nut_half_height > self.lift_height
        offset = np.abs(pos[:2] - np.asarray(self.peg_position))
        placed = bool(np.all(offset < self.place_tolerance)) and height < self.place_height
        return [bool(reached), bool(lifted), placed]
