"""Stack: put one cube on another (the block-stacking task of Zhu et al. 2018)."""

from __future__ import annotations

import numpy as np

from manipagents.envs.base import ManipulationEnv
from manipagents.envs.geometry import wxyz_to_xyzw
from manipagents.envs.rewards import STACK_STAGES

__all__ = ["Stack"]


class Stack(ManipulationEnv):
    """Stack the 4 cm cube A on the 5 cm cube B and let go of it.

    Initial state: both cube centres uniform in a 16 cm x 16 cm square at the table
    centre, at least 10 cm apart, each with a uniformly random rotation about z (robosuite's
    Stack ranges). Success: A touches B, A's centre is above B's top face, and the gripper
    no longer holds A. `object` (23-D, robosuite's Stack layout): A position (3) and
    quaternion `(x, y, z, w)` (4), B position (3) and quaternion (4), end-effector minus A
    position (3), end-effector minus B position (3), B minus A position (3). Stages (Zhu et
    al. App. C, block stacking): reach A (0.125), lift A (0.25), stack (success, 1.0).
    """

    xml_file = "stack.xml"
    stages = STACK_STAGES
    object_dim = 23
    task_description = "stack the red cube on the green cube"
    default_horizon = 500
    half_a = 0.02
    half_b = 0.025
    init_range = 0.08
    min_distance = 0.1
    lift_height = 0.04
    reach_distance = 0.03

    def _setup(self) -> None:
        m = self.model
        self._cube_a, self._cube_b = m.body("cubeA").id, m.body("cubeB").id
        self._qpos_a = self._free_joint_qpos("cubeA_free")
        self._qpos_b = self._free_joint_qpos("cubeB_free")
        self._mask_a = self._geom_mask([m.geom("cubeA").id])
        self._mask_b = self._geom_mask([m.geom("cubeB").id])

    def _randomize(self, rng: np.random.Generator) -> None:
        while True:
            a, b = rng.uniform(-self.init_range, self.init_range, (2, 2))
            if np.linalg.norm(a - b) >= self.min_distance:
                break
        self._set_free_pose(self._qpos_a, (*a, self.table_height + self.half_a), rng.uniform(-np.pi, np.pi))
        self._set_free_pose(self._qpos_b, (*b, self.table_height + self.half_b), rng.uniform(-np.pi, np.pi))

    def _object_obs(self) -> np.ndarray:
        d = self.data
        pa, pb = d.xpos[self._cube_a], d.xpos[self._cube_b]
        eef = d.site_xpos[self._eef_site]
        return np.concatenate(
            [
                pa,
                wxyz_to_xyzw(d.xquat[self._cube_a]),
                pb,
                wxyz_to_xyzw(d.xquat[self._cube_b]),
                eef - pa,
                eef - pb,
                pb - pa,
            ]
        )

    def _stage_conditions(self) -> list[bool]:
        d = self.data
        pa, pb = d.xpos[self._cube_a], d.xpos[self._cube_b]
        reached = np.linalg.norm(d.site_xpos[self._eef_site] - pa) < self.reach_distance
        lifted = pa[2] > self.table_height + self.half_a + self.lift_height
        stacked = (
            pa[2] > pb[2] + self.half_b
            and self._touching(self._mask_a, self._mask_b)
            and not any(self._touching(finger, self._mask_a) for finger in self._finger_masks)
        )
        return [bool(reached), bool(lifted), bool(stacked)]
