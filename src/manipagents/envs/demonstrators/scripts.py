"""Task scripts: where to grasp each task's object and how to carry it to its goal.

A script reads the low-dim observation dict (`object` and proprioception, see the task
classes for the layouts) and returns targets for the end effector; the generic
[`ScriptedOperator`][manipagents.envs.demonstrators.operator.ScriptedOperator] turns them into
actions. Carry phases track the *object*: the end-effector target is the current
end-effector position shifted by the object's remaining error, so the object, not the
gripper, ends on the goal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from manipagents.envs.geometry import quat_to_mat, xyzw_to_wxyz, yaw_of
from manipagents.envs.tasks import Lift, NutAssemblySquare, PickPlaceCan, Stack

__all__ = ["Grasp", "Phase", "TaskScript", "LiftScript", "CanScript", "SquareScript", "StackScript", "SCRIPTS"]

Obs = Mapping[str, np.ndarray]
TABLE = Lift.table_height


@dataclass(frozen=True)
class Grasp:
    """Where to pinch: end-effector position, hand yaw, and the yaw symmetry of the grasp
    (`period`: yaw + k * period grasps equally well; `None`: any yaw does)."""

    pos: np.ndarray
    yaw: float
    period: float | None = np.pi / 2


@dataclass(frozen=True)
class Phase:
    """One motion of a carry sequence.

    `target(obs)` is the end-effector position to move to; the phase is over once it is
    within `tolerance` (then `hold` more steps are spent there). `gripper` is the
    gripper command during the phase (-1 open, +1 closed). `holding` says whether the
    object must stay in the hand (a drop ends the attempt). `fast` phases move at the
    largest action (the throw of a toss). With `align_xy`, the gripper does not go down
    while it is farther than that from the target horizontally. `yaw(obs)`, if given,
    is the hand yaw to turn to (otherwise the grasp yaw is kept).
    """

    name: str
    target: Callable[[Obs], np.ndarray]
    gripper: float = 1.0
    tolerance: float = 0.01
    hold: int = 0
    holding: bool = True
    fast: bool = False
    align_xy: float | None = None
    yaw: Callable[[Obs], float] | None = None


class TaskScript:
    """How to grasp and place one task's object (subclasses fill in the geometry)."""

    hold_tolerance = 0.03  # object displacement in the hand that counts as a drop

    def object_pos(self, obs: Obs) -> np.ndarray:
        """Position of the manipulated object."""
        return np.asarray(obs["object"][:3], dtype=np.float64)

    def grasp(self, obs: Obs) -> Grasp:
        """Pinch point (end-effector target), hand yaw and symmetry for grasping."""
        raise NotImplementedError

    def carry(self) -> list[Phase]:
        """Phases after a successful grasp, up to letting go and backing off."""
        raise NotImplementedError

    def toss(self) -> list[Phase]:
        """Phases that throw the object out of the workspace (paired-dataset failures)."""
        lift = self.carry()[0]
        swing = np.array([0.3, -0.25, 1.05])
        return [
            lift,
            Phase("swing", lambda o: swing, tolerance=0.15, fast=True),
            # let go while still swinging outwards, then watch the object fly off
            Phase("throw", lambda o: swing + 0.2, gripper=-1.0, tolerance=1.0, hold=12,
                  holding=False, fast=True),
        ]

    def placed(self, obs: Obs) -> bool:
        """The operator's judgement that the object is where it should be."""
        raise NotImplementedError

    # helpers -------------------------------------------------------------------------
    def _move_object(self, obs: Obs, goal: np.ndarray) -> np.ndarray:
        """End-effector target that brings the tracked object to `goal`."""
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64) + goal - self.object_pos(obs)

    @staticmethod
    def _up(height: float) -> Callable[[Obs], np.ndarray]:
        def target(obs: Obs) -> np.ndarray:
            eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
            return np.array([eef[0], eef[1], height])

        return target


class LiftScript(TaskScript):
    """Pinch the cube at its centre, aligned with its faces, and raise it 10 cm."""

    def grasp(self, obs: Obs) -> Grasp:
        return Grasp(self.object_pos(obs), yaw_of(xyzw_to_wxyz(obs["object"][3:7])))

    def carry(self) -> list[Phase]:
        height = TABLE + Lift.cube_half_size + 0.1

        def lift(obs: Obs) -> np.ndarray:
            cube = self.object_pos(obs)
            return self._move_object(obs, np.array([cube[0], cube[1], height]))

        return [Phase("lift", lift, tolerance=0.01)]

    def placed(self, obs: Obs) -> bool:
        return bool(self.object_pos(obs)[2] > TABLE + Lift.cube_half_size + Lift.lift_height)


class CanScript(TaskScript):
    """Grasp the can's upper half from above, carry it over the target bin, drop it in.

    A can knocked over is pinched across its middle, the fingers closing perpendicular to
    its axis.
    """

    carry_height = TABLE + PickPlaceCan.can_half_height + 0.11

    def grasp(self, obs: Obs) -> Grasp:
        pos = self.object_pos(obs)
        axis = quat_to_mat(xyzw_to_wxyz(obs["object"][3:7]))[:, 2]
        if abs(axis[2]) > 0.7:
            return Grasp(pos + np.array([0.0, 0.0, 0.03]), 0.0, None)
        return Grasp(pos, float(np.arctan2(axis[1], axis[0])), np.pi)

    def carry(self) -> list[Phase]:
        tx, ty = PickPlaceCan.target_center
        above = np.array([tx, ty, self.carry_height])
        inside = np.array([tx, ty, TABLE + PickPlaceCan.can_half_height + 0.015])

        def lift(obs: Obs) -> np.ndarray:
            can = self.object_pos(obs)
            return self._move_object(obs, np.array([can[0], can[1], self.carry_height]))

        return [
            Phase("lift", lift, tolerance=0.015),
            Phase("move", lambda o: self._move_object(o, above), tolerance=0.01),
            Phase("lower", lambda o: self._move_object(o, inside), tolerance=0.008, align_xy=0.01),
            Phase("release", lambda o: self._move_object(o, inside), gripper=-1.0, tolerance=1.0,
                  hold=4, holding=False),
            Phase("retreat", self._up(self.carry_height + 0.05), gripper=-1.0, holding=False),
        ]

    def placed(self, obs: Obs) -> bool:
        pos = self.object_pos(obs)
        offset = np.abs(pos[:2] - np.asarray(PickPlaceCan.target_center))
        bottom = pos[2] - PickPlaceCan.can_half_height - TABLE
        return bool(np.all(offset < PickPlaceCan.target_half_size) and bottom < PickPlaceCan.place_tolerance)


class SquareScript(TaskScript):
    """Pinch the nut's handle across its width, bring the ring over the peg, lower it on."""

    hold_tolerance = 0.04
    carry_height = TABLE + NutAssemblySquare.peg_height + 0.035

    def grasp(self, obs: Obs) -> Grasp:
        quat = xyzw_to_wxyz(obs["object"][3:7])
        handle = self.object_pos(obs) + quat_to_mat(quat) @ np.array(
            [NutAssemblySquare.handle_offset, 0.0, 0.0]
        )
        return Grasp(handle + np.array([0.0, 0.0, 0.01]), yaw_of(quat), np.pi)

    def carry(self) -> list[Phase]:
        px, py = NutAssemblySquare.peg_position
        above = np.array([px, py, self.carry_height])
        down = np.array([px, py, TABLE + NutAssemblySquare.nut_half_height + 0.01])

        def lift(obs: Obs) -> np.ndarray:
            nut = self.object_pos(obs)
            return self._move_object(obs, np.array([nut[0], nut[1], self.carry_height]))

        def square_to_peg(obs: Obs) -> float:
            """Hand yaw that turns the nut's square hole parallel to the peg's faces."""
            misalignment = (yaw_of(xyzw_to_wxyz(obs["object"][3:7])) + np.pi / 4) % (np.pi / 2) - np.pi / 4
            return yaw_of(xyzw_to_wxyz(obs["robot0_eef_quat"])) - misalignment

        return [
            Phase("lift", lift, tolerance=0.015),
            Phase("move", lambda o: self._move_object(o, above), tolerance=0.004, yaw=square_to_peg),
            Phase("lower", lambda o: self._move_object(o, down), tolerance=0.01, align_xy=0.003,
                  yaw=square_to_peg),
            Phase("release", lambda o: self._move_object(o, down), gripper=-1.0, tolerance=1.0,
                  hold=4, holding=False),
            Phase("retreat", self._up(self.carry_height), gripper=-1.0, holding=False),
        ]

    def placed(self, obs: Obs) -> bool:
        pos = self.object_pos(obs)
        offset = np.abs(pos[:2] - np.asarray(NutAssemblySquare.peg_position))
        return bool(
            np.all(offset < NutAssemblySquare.place_tolerance)
            and pos[2] - TABLE < NutAssemblySquare.place_height
        )


class StackScript(TaskScript):
    """Pinch cube A, lift it over cube B, set it down on B's top face and let go."""

    def grasp(self, obs: Obs) -> Grasp:
        return Grasp(self.object_pos(obs), yaw_of(xyzw_to_wxyz(obs["object"][3:7])))

    @staticmethod
    def _cube_b(obs: Obs) -> np.ndarray:
        return np.asarray(obs["object"][7:10], dtype=np.float64)

    def carry(self) -> list[Phase]:
        top = Stack.half_b * 2 + TABLE
        carry_z = top + Stack.half_a + 0.035
        place_z = top + Stack.half_a + 0.004

        def lift(obs: Obs) -> np.ndarray:
            a = self.object_pos(obs)
            return self._move_object(obs, np.array([a[0], a[1], carry_z]))

        def over(z: float) -> Callable[[Obs], np.ndarray]:
            def target(obs: Obs) -> np.ndarray:
                b = self._cube_b(obs)
                return self._move_object(obs, np.array([b[0], b[1], z]))

            return target

        return [
            Phase("lift", lift, tolerance=0.015),
            Phase("move", over(carry_z), tolerance=0.005),
            Phase("lower", over(place_z), tolerance=0.006, align_xy=0.005),
            Phase("release", over(place_z), gripper=-1.0, tolerance=1.0, hold=4, holding=False),
            Phase("retreat", self._up(carry_z + 0.05), gripper=-1.0, holding=False),
        ]

    def placed(self, obs: Obs) -> bool:
        a, b = self.object_pos(obs), self._cube_b(obs)
        return bool(np.all(np.abs(a[:2] - b[:2]) < Stack.half_b) and a[2] > b[2] + Stack.half_b)


SCRIPTS: dict[str, type[TaskScript]] = {
    "Lift": LiftScript,
    "PickPlaceCan": CanScript,
    "NutAssemblySquare": SquareScript,
    "Stack": StackScript,
}
