"""The scripted operator: a task script driven by an operator profile.

Each attempt is *approach* (above the grasp point, gripper open, hand turned to the
object), *descend*, *close* (wait `settle` steps), then the script's carry phases. A
missed grasp (the fingers closed on nothing), a drop, a stuck phase or an object that
ends up in the wrong place makes the operator back off upwards and start a new attempt.
Motions are proportional steps towards the target, capped at the profile's speed, plus
temporally correlated noise; pauses happen at phase starts with a probability that grows
with the number of failed attempts, so actions depend on the episode's history.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from manipagents.envs.base import HAND_DOWN, POS_SCALE, ROT_SCALE
from manipagents.envs.demonstrators.profiles import OperatorProfile
from manipagents.envs.demonstrators.scripts import Phase, TaskScript
from manipagents.envs.geometry import quat_conj, quat_mul, quat_to_mat, quat_to_rotvec, xyzw_to_wxyz, yaw_of, yaw_quat

__all__ = ["ScriptedOperator"]

Obs = Mapping[str, np.ndarray]
_MIN_GRASP_WIDTH = 0.008  # finger opening below which nothing is between the fingers
_STALL_STEPS = 30  # steps without getting _PROGRESS closer to the target
_PROGRESS = 0.002
_DESCEND_XY_TOLERANCE = 0.008
_ROT_GAIN = 0.5
_MIN_SLOWDOWN = 0.6
_NOISE_DISTANCE = 0.04
_MAX_ROT_STEP = 0.2


class ScriptedOperator:
    """A demonstrator: `reset(obs)` at the episode start, then `act(obs)` every step.

    Args:
        script: the task's [`TaskScript`][manipagents.envs.demonstrators.scripts.TaskScript].
        profile: the operator's [`OperatorProfile`][manipagents.envs.demonstrators.profiles.OperatorProfile].
        seed: seed of the operator's own randomness (noise, aiming, hesitation).

    `done` becomes true when the operator considers the demonstration over (placed and
    backed off, thrown the object away, or given up). `failures` counts failed attempts.
    """

    def __init__(self, script: TaskScript, profile: OperatorProfile, seed: int | None = None) -> None:
        self.script = script
        self.profile = profile
        self.rng = np.random.default_rng(seed)
        self.done = False
        self.failures = 0

    # ------------------------------------------------------------------ episode control
    def reset(self, obs: Obs) -> None:
        self.done = False
        self.failures = 0
        self.attempts = 0
        self._noise = np.zeros(3)
        self._rotation_noise = np.zeros(3)
        self._gripper = -1.0
        self._yaw = yaw_of(xyzw_to_wxyz(obs["robot0_eef_quat"]))
        self._start_attempt(obs)

    def _start_attempt(self, obs: Obs) -> None:
        p = self.profile
        self.attempts += 1
        self._aim = self.rng.normal(0.0, p.aim_error, 3) * np.array([1.0, 1.0, 0.5])
        if self.rng.random() < p.early_close:
            self._aim[2] += self.rng.uniform(0.03, 0.05)
        self._grasp_yaw: float | None = None
        self._held_offset: np.ndarray | None = None
        carry = self.script.toss() if p.toss else self.script.carry()
        self._phases: list[Phase] = [
            Phase("approach", self._approach_target, gripper=-1.0, tolerance=0.012, holding=False),
            Phase("descend", self._grasp_target, gripper=-1.0, tolerance=0.006, holding=False,
                  align_xy=_DESCEND_XY_TOLERANCE),
            Phase("close", self._grasp_target, gripper=1.0, tolerance=1.0, hold=p.settle, holding=False),
            *carry,
        ]
        self._enter(0)

    def _enter(self, index: int) -> None:
        p = self.profile
        self._phase_index = index
        self._best_distance = np.inf
        self._stalled = 0
        self._hold_left = None
        chance = p.hesitation + p.hesitation_growth * self.failures
        self._pause_left = int(self.rng.integers(p.pause[0], p.pause[1] + 1)) if self.rng.random() < chance else 0

    def _fail(self, obs: Obs) -> None:
        """Back off upwards with the gripper open, then try again."""
        self.failures += 1
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        up = eef + np.array([0.0, 0.0, self.profile.approach_height])
        self._phases = [Phase("back_off", lambda o: up, gripper=-1.0, tolerance=0.015, holding=False)]
        self._enter(0)

    # ------------------------------------------------------------------ targets
    def _approach_target(self, obs: Obs) -> np.ndarray:
        grasp = self.script.grasp(obs)
        # the grasp yaw closest to the one chosen so far (the hand's at the start), so the
        # choice among symmetric grasps does not flip while the hand turns
        reference = self._yaw if self._grasp_yaw is None else self._grasp_yaw
        if grasp.period is None:
            self._grasp_yaw = reference
        else:
            self._grasp_yaw = grasp.yaw + grasp.period * np.round((reference - grasp.yaw) / grasp.period)
        return grasp.pos + self._aim + np.array([0.0, 0.0, self.profile.approach_height])

    def _grasp_target(self, obs: Obs) -> np.ndarray:
        return self.script.grasp(obs).pos + self._aim

    # ------------------------------------------------------------------ acting
    def act(self, obs: Obs) -> np.ndarray:
        """The next 7-D action (float32, in `[-1, 1]`)."""
        self._yaw = yaw_of(xyzw_to_wxyz(obs["robot0_eef_quat"]))
        if self.done:
            return self._action(obs, None, self._gripper)
        phase = self._phases[self._phase_index]
        if self._pause_left > 0:  # hesitating: hold still, the gripper as it was
            self._pause_left -= 1
            return self._action(obs, None, self._gripper)
        goal = phase.target(obs)
        self._check(obs, phase, goal)
        if self._phases[self._phase_index] is not phase or self.done:
            return self._action(obs, None, self._gripper)
        if phase.yaw is not None:
            self._grasp_yaw = phase.yaw(obs)
        target = goal.copy()
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if phase.align_xy is not None and np.linalg.norm(goal[:2] - eef[:2]) > phase.align_xy:
            target[2] = max(target[2], eef[2])  # line up before going down
        self._gripper = phase.gripper
        return self._action(obs, target, phase.gripper, fast=phase.fast)

    def _check(self, obs: Obs, phase: Phase, target: np.ndarray) -> None:
        """Advance the phase machine: reached, held long enough, dropped, stuck."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if phase.holding and self._held_offset is not None:
            moved = np.linalg.norm(self._offset_in_hand(obs) - self._held_offset)
            if moved > self.script.hold_tolerance:
                self._fail(obs)
                return
        distance = float(np.linalg.norm(target - eef))
        if distance < self._best_distance - _PROGRESS:
            self._best_distance, self._stalled = distance, 0
        else:
            self._stalled += 1
        if self._stalled > _STALL_STEPS:
            self._fail(obs)  # no progress for a while: stuck
            return
        reached = distance < phase.tolerance
        if phase.name == "approach":
            turn = (self._grasp_yaw - self._yaw + np.pi) % (2 * np.pi) - np.pi
            reached = reached and abs(turn) < 0.08
        if self._hold_left is None and reached:
            self._hold_left = phase.hold
        if self._hold_left is None:
            return
        if self._hold_left > 0:
            self._hold_left -= 1
            return
        self._finish(obs, phase)

    def _finish(self, obs: Obs, phase: Phase) -> None:
        if phase.name == "back_off":
            if self.attempts >= self.profile.max_attempts and not self.profile.persistent:
                self.done = True
                return
            self._start_attempt(obs)
            return
        if phase.name == "close":
            width = float(obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1])
            if width < _MIN_GRASP_WIDTH:
                self._fail(obs)
                return
            self._held_offset = self._offset_in_hand(obs)
        if self._phase_index + 1 < len(self._phases):
            self._enter(self._phase_index + 1)
            return
        if self.profile.toss or self.script.placed(obs):
            self.done = True
        else:
            self._fail(obs)

    def _offset_in_hand(self, obs: Obs) -> np.ndarray:
        """Object position relative to the end effector, in the hand frame."""
        offset = self.script.object_pos(obs) - np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        return quat_to_mat(xyzw_to_wxyz(obs["robot0_eef_quat"])).T @ offset

    def _action(self, obs: Obs, target: np.ndarray | None, gripper: float, *, fast: bool = False) -> np.ndarray:
        p = self.profile
        action = np.zeros(7)
        distance = 0.0
        limit = POS_SCALE if fast else p.speed * max(p.slowdown**self.failures, _MIN_SLOWDOWN)
        if target is not None:
            error = target - np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
            distance = float(np.linalg.norm(error))
            step = p.gain * error
            if p.gain * distance > limit:
                step *= limit / (p.gain * distance)
            action[:3] = step / POS_SCALE
        if p.noise > 0:
            # motor noise grows with the distance still to cover: fine positioning is steadier
            scale = 0.1 + 0.9 * min(distance / _NOISE_DISTANCE, 1.0)
            fresh = self.rng.normal(0.0, p.noise * scale * limit / POS_SCALE, 3)
            self._noise = p.noise_corr * self._noise + np.sqrt(1.0 - p.noise_corr**2) * fresh
            action[:3] += self._noise
        yaw = self._grasp_yaw if self._grasp_yaw is not None else self._yaw
        desired = quat_mul(yaw_quat(yaw), HAND_DOWN)
        error = quat_to_rotvec(quat_mul(desired, quat_conj(xyzw_to_wxyz(obs["robot0_eef_quat"]))))
        rot = _ROT_GAIN * error
        norm = float(np.linalg.norm(rot))
        if norm > _MAX_ROT_STEP:
            rot *= _MAX_ROT_STEP / norm
        action[3:6] = rot / ROT_SCALE
        if p.rotation_noise > 0:
            fresh = self.rng.normal(0.0, p.rotation_noise, 3)
            self._rotation_noise = p.noise_corr * self._rotation_noise + np.sqrt(1.0 - p.noise_corr**2) * fresh
            action[3:6] += self._rotation_noise
        action[6] = gripper
        return np.clip(action, -1.0, 1.0).astype(np.float32)
