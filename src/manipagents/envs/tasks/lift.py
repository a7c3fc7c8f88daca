"""Lift: pick the cube up from the centre of the table (robomimic App. E.1)."""

from __future__ import annotations

import numpy as np

from manipagents.envs.base import ManipulationEnv
from manipagents.envs.geometry import wxyz_to_xyzw
from manipagents.envs.rewards import LIFT_STAGES

__all__ = ["Lift"]


class Lift(ManipulationEnv):
    """Lift a 4 cm cube more than 4 cm above the table.

    Initial state: cube centre uniform in a 6 cm x 6 cm square at the table centre, with a
    uniformly random rotation about z (robosuite's Lift ranges). `object` (10-D): cube
    position (3), cube quaternion `(x, y, z, w)` (4), end-effector position minus cube
    position (3; robosuite's `gripper_to_cube_pos`). Stages (Zhu et al. App. C, block
    lifting): reach (grip site within 3 cm of the cube centre, 0.125), lift (success, 1.0).
    """

    xml_file = "lift.xml"
    stages = LIFT_STAGES
    object_dim = 10
    task_description = "lift the cube"
    cube_half_size = 0.02
    init_range = 0.03
    lift_height = 0.04
    reach_distance = 0.03

    def _setup(self) -> None:
        self._cube = self.model.body("cube").id
        self._cube_qpos = self._free_joint_qpos("cube_free")

    def _randomize(self, rng: np.random.Generator) -> None:
        x, y = rng.uniform(-self.init_range, self.init_range, 2)
        self._set_free_pose(
            self._cube_qpos,
            (x, y, self.table_height + self.cube_half_size),
            rng.uniform(-np.pi, np.pi),
        )

    def _object_obs(self) -> np.ndarray:
        d = self.data
        pos = d.xpos[self._cube]
        eef = d.site_xpos[self._eef_site]
        return np.concatenate([pos, wxyz_to_xyzw(d.xquat[self._cube]), eef - pos])

    def _stage_conditions(self) -> list[bool]:
        d = self.data
        pos = d.xpos[self._cube]
        reached = np.linalg.norm(d.site_xpos[self._eef_site] - pos) < self.reach_distance
        lifted = pos[2] > self.table_height + self.cube_half_size + self.lift_height
        return [bool(reached), bool(lifted)]
