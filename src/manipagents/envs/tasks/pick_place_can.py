"""PickPlaceCan: move a can from one bin into a smaller target bin (robomimic App. E.1)."""

from __future__ import annotations

import numpy as np

from manipagents.envs.base import ManipulationEnv
from manipagents.envs.geometry import relative_pose, wxyz_to_xyzw
from manipagents.envs.rewards import PLACE_STAGES

__all__ = ["PickPlaceCan", "pose_object_obs"]


def pose_object_obs(
    pos: np.ndarray, quat: np.ndarray, eef_pos: np.ndarray, eef_quat: np.ndarray
) -> np.ndarray:
    """14-D object observation of robomimic App. E.1 (Can, Square).

    Absolute position (3) and quaternion `(x, y, z, w)` (4), then the object's pose in
    the end-effector frame: position (3) and quaternion `(x, y, z, w)` (4).
    """
    rel_pos, rel_quat = relative_pose(pos, quat, eef_pos, eef_quat)
    return np.concatenate([pos, wxyz_to_xyzw(quat), rel_pos, wxyz_to_xyzw(rel_quat)])


class PickPlaceCan(ManipulationEnv):
    """Pick the can (radius 3 cm, height 12 cm) out of the source bin and put it in the target bin.

    Initial state: can upright anywhere inside the source bin (centre `(0, -0.2)`,
    20 cm x 20 cm inside, the can kept 1 cm off the walls) with a uniformly random
    rotation about z. Success: the can's centre is inside the target bin's 12 cm x 12 cm
    footprint (centre `(0, 0.2)`) and its bottom is within 3 cm of the bin floor.
    `object` (14-D): see `pose_object_obs`. Stages: reach (grip site within 4 cm
    of the can axis point at grasp height, 0.125), lift (can bottom 4 cm above the table,
    0.25), place (success, 1.0).
    """

    xml_file = "pick_place_can.xml"
    stages = PLACE_STAGES
    object_dim = 14
    task_description = "put the can into the target bin"
    can_radius = 0.03
    can_half_height = 0.06
    source_center = (0.0, -0.2)
    source_half_size = 0.1
    target_center = (0.0, 0.2)
    target_half_size = 0.06
    wall_height = 0.05
    place_tolerance = 0.03
    lift_height = 0.04
    reach_distance = 0.04

    def _setup(self) -> None:
        self._can = self.model.body("can").id
        self._can_qpos = self._free_joint_qpos("can_free")

    def _randomize(self, rng: np.random.Generator) -> None:
        half = self.source_half_size - self.can_radius - 0.01
        x, y = np.asarray(self.source_center) + rng.uniform(-half, half, 2)
        self._set_free_pose(
            self._can_qpos,
            (x, y, self.table_height + self.can_half_height),
            rng.uniform(-np.pi, np.pi),
        )

    def _object_obs(self) -> np.ndarray:
        d = self.data
        return pose_object_obs(
            d.xpos[self._can], d.xquat[self._can], d.site_xpos[self._eef_site], d.xquat[self._hand]
        )

    def _stage_conditions(self) -> list[bool]:
        d = self.data
        pos = d.xpos[self._can]
        bottom = pos[2] - self.can_half_height - self.table_height
        eef = d.site_xpos[self._eef_site]
        reached = np.linalg.norm(eef - pos) < self.reach_distance + 0.03
        lifted = bottom > self.lift_height
        offset = np.abs(pos[:2] - np.asarray(self.target_center))
        placed = bool(np.all(offset < self.target_half_size)) and bottom < self.place_tolerance
        return [bool(reached), bool(lifted), placed]
