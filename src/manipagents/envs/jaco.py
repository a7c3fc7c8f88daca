"""dm_control's Jaco manipulation tasks (the arm of Zhu et al. 2018) as TorchRL environments.

`make_env("jaco/lift_brick_features")` (or `stack_2_bricks`, `*_vision`) loads
`dm_control.manipulation` and wraps it with TorchRL's `DMControlWrapper`; the
observations are renamed onto our keys:

=========================================== ===========================================
dm_control observation                      key
=========================================== ===========================================
`jaco_arm/joints_pos` [6, 2] (sin, cos)   `("observation", "robot0_joint_pos_sin")` [6],
                                            `("observation", "robot0_joint_pos_cos")` [6]
`jaco_arm/joints_vel` [6]                 `("observation", "robot0_joint_vel")`
`jaco_arm/joints_torque` [6]              `("observation", "robot0_joint_torque")`
`jaco_arm/jaco_hand/joints_pos` [3]       `("observation", "robot0_gripper_qpos")`
`jaco_arm/jaco_hand/joints_vel` [3]       `("observation", "robot0_gripper_qvel")`
`jaco_arm/jaco_hand/pinch_site_pos` [3]   `("observation", "robot0_eef_pos")`
`jaco_arm/jaco_hand/pinch_site_rmat` [9]  `("observation", "robot0_eef_quat")` (x, y, z, w)
brick poses (`*_features` only)           `("observation", "object")`: lift 10-D
                                            (brick pos, quat, eef - brick), stack 23-D
                                            (our Stack layout, moving brick first)
`front_close` image (`*_vision` only)   `("observation", "images", "agentview")`
=========================================== ===========================================

plus `"state"` (dm_control's physics state: qpos, qvel, act), `"success"` (the task's
own reward reaches 1: brick lifted above the target height / bricks stacked) and
`"stage"` (Zhu et al. App. C: lift = reach 0.125, lift 1.0; stack = reach 0.125, lift
0.25, stack 1.0). Actions are dm_control's 9-D joint velocities (six arm joints in rad/s,
three finger velocities), bounded by the actuator ranges; control runs at 25 Hz
(dm_control's control step of 40 ms). `reward` is `"sparse"`, `"staged"` or
`"native"` (dm_control's shaped reward).
"""

from __future__ import annotations

import functools
from typing import Any

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import DMControlWrapper, TransformedEnv

from manipagents.envs.demonstrators.profiles import OperatorProfile
from manipagents.envs.geometry import quat_conj, quat_mul, quat_to_rotvec, wxyz_to_xyzw, xyzw_to_wxyz, yaw_of, yaw_quat
from manipagents.envs.registry import default_horizon
from manipagents.envs.rewards import LIFT_STAGES, STACK_STAGES, StagedReward
from manipagents.envs.torchrl_env import wrap_env

__all__ = ["JacoEnv", "JacoDemonstrator", "make_jaco_env", "JACO_TASKS"]

JACO_TASKS = ("lift_brick", "stack_2_bricks")
_HAND = "jaco_arm/jaco_hand/"
_REACH_DISTANCE = 0.03
_LIFT_HEIGHT = 0.05
_JACO_LIFT_TO = 0.42  # dm_control's lift target: the brick's lowest vertex 0.3 m above the floor


def _split_name(name: str, obs_mode: str) -> tuple[str, str]:
    """`"jaco/lift_brick[_features|_vision]"` -> (dm_control env name, base task)."""
    body = name.removeprefix("jaco/")
    for suffix in ("_features", "_vision"):
        if body.endswith(suffix):
            base = body.removesuffix(suffix)
            break
    else:
        base = body
        body = f"{body}_{'features' if obs_mode == 'low_dim' else 'vision'}"
    if base not in JACO_TASKS:
        raise ValueError(f"unknown Jaco task {name!r}; expected jaco/<{'|'.join(JACO_TASKS)}>[_features|_vision]")
    return body, base


def _rmat_to_quat(rmat: np.ndarray) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rmat, dtype=np.float64).reshape(9))
    return quat


class JacoEnv(DMControlWrapper):
    """A dm_control Jaco task with our observation keys, success, stage and state.

    Args:
        task: `"jaco/<task>_features"` or `"jaco/<task>_vision"`.
        reward: `"sparse"`, `"staged"` or `"native"`.
        terminate_on_success: end the episode at the first success.
        seed: seed of dm_control's task randomness.
        device: output device.

    `reset(state=s)` starts from a stored physics state.
    """

    def __init__(
        self,
        task: str = "jaco/lift_brick_features",
        *,
        reward: str = "sparse",
        terminate_on_success: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        from dm_control import manipulation

        if reward not in ("sparse", "staged", "native"):
            raise ValueError(f"reward must be 'sparse', 'staged' or 'native', got {reward!r}")
        self.dm_name, self.base_task = _split_name(task, "low_dim")
        self.reward_mode = reward
        self.terminate_on_success = terminate_on_success
        self.stages: StagedReward = LIFT_STAGES if self.base_task == "lift_brick" else STACK_STAGES
        env = manipulation.load(self.dm_name, seed=seed)
        super().__init__(env, device=device)

    def _check_kwargs(self, kwargs: dict) -> None:
        from dm_control import composer

        if not isinstance(kwargs.get("env"), composer.Environment):
            raise TypeError("JacoEnv wraps a dm_control.composer.Environment (dm_control.manipulation)")

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        # composer environments draw their episode initialisations from _random_state
        self._env._random_state = np.random.RandomState(seed)
        self.reset()

    # ------------------------------------------------------------------ specs
    def _make_specs(self, env) -> None:
        self._env.reset()  # composer compiles the episode's model (and its state size) at reset
        super()._make_specs(env)
        dm_spec = self._env.observation_spec()
        self._has_features = any(k.endswith("/position") for k in dm_spec)
        obs = Composite(shape=())
        vec = functools.partial(Unbounded, dtype=torch.float32, device=self.device)
        for key, n in (
            ("robot0_joint_pos_sin", 6), ("robot0_joint_pos_cos", 6), ("robot0_joint_vel", 6),
            ("robot0_joint_torque", 6), ("robot0_gripper_qpos", 3), ("robot0_gripper_qvel", 3),
            ("robot0_eef_pos", 3), ("robot0_eef_quat", 4),
        ):
            obs[key] = vec(shape=(n,))
        if self._has_features:
            obs["object"] = vec(shape=(10 if self.base_task == "lift_brick" else 23,))
        if "front_close" in dm_spec:
            h, w, c = dm_spec["front_close"].shape[-3:]
            obs["images", "agentview"] = Bounded(0, 255, shape=(h, w, c), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(
            observation=obs,
            state=Unbounded(shape=(self.physics.get_state().shape[0],), dtype=torch.float64, device=self.device),
            success=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            stage=Bounded(0, self.stages.num_stages - 1, shape=(1,), dtype=torch.int64, device=self.device),
            shape=(),
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)

    @property
    def physics(self):
        return self._env.physics

    # ------------------------------------------------------------------ reading
    def _brick_names(self) -> list[str]:
        """Observation prefixes of the bricks, the one to move first."""
        task = self._env.task
        if self.base_task == "lift_brick":
            props = [task._prop]
        else:  # dm_control stacks bricks[desired_order[1]] onto bricks[desired_order[0]]
            order = task._desired_order
            props = [task._bricks[order[1]], task._bricks[order[0]]]
        return [p.mjcf_model.model for p in props]

    def _bricks(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre position, wxyz quaternion) of the bricks, the one to move first.

        The same values as dm_control's `<brick>/position` and `/orientation`
        observables, read from the physics so that the vision variants have them too.
        """
        data = self.physics.named.data
        return [
            (data.site_xpos[f"{n}/bounding_box"].copy(), data.xquat[f"{n}/"].copy()) for n in self._brick_names()
        ]

    def _success(self) -> bool:
        return bool(self._env.task.get_reward(self.physics) >= 1.0 - 1e-6)

    def _stage(self, success: bool) -> int:
        if success:
            return self.stages.success_stage
        pinch = self.physics.bind(self._env.task._hand.pinch_site).xpos
        bricks = self._bricks()
        pos = bricks[0][0]
        reached = np.linalg.norm(pinch - pos) < _REACH_DISTANCE
        if self.base_task == "stack_2_bricks" and pos[2] > bricks[1][0][2] + _LIFT_HEIGHT:
            return 2
        return int(reached)

    def read_obs(self, observations: dict[str, Any]) -> dict[str, Any]:
        o = {k: np.asarray(v)[0] for k, v in observations.items()}
        joints = o["jaco_arm/joints_pos"]
        eef = o[_HAND + "pinch_site_pos"]
        eef_quat = _rmat_to_quat(o[_HAND + "pinch_site_rmat"])
        obs = {
            "robot0_joint_pos_sin": joints[:, 0],
            "robot0_joint_pos_cos": joints[:, 1],
            "robot0_joint_vel": o["jaco_arm/joints_vel"],
            "robot0_joint_torque": o["jaco_arm/joints_torque"],
            "robot0_gripper_qpos": o[_HAND + "joints_pos"],
            "robot0_gripper_qvel": o[_HAND + "joints_vel"],
            "robot0_eef_pos": eef,
            "robot0_eef_quat": wxyz_to_xyzw(eef_quat),
        }
        if self._has_features:
            bricks = self._bricks()
            parts = []
            for pos, quat in bricks:
                parts += [pos, wxyz_to_xyzw(quat)]
            parts += [eef - p for p, _ in bricks]
            if len(bricks) == 2:
                parts.append(bricks[1][0] - bricks[0][0])
            obs["object"] = np.concatenate(parts)
        out: dict[str, Any] = {"observation": {k: torch.as_tensor(v, dtype=torch.float32) for k, v in obs.items()}}
        if "front_close" in o:
            out["observation"]["images"] = {"agentview": torch.as_tensor(o["front_close"])}
        success = self._success()
        out["state"] = torch.as_tensor(self.physics.get_state(), dtype=torch.float64)
        out["success"] = torch.tensor([success])
        out["stage"] = torch.tensor([self._stage(success)], dtype=torch.int64)
        return out

    def read_reward(self, reward: float) -> torch.Tensor:
        if self.reward_mode == "native":
            value = float(reward or 0.0)
        else:
            success = self._success()
            value = self.stages(self._stage(success)) if self.reward_mode == "staged" else float(success)
        return torch.tensor([value], dtype=torch.float32)

    def read_done(self, terminated=None, truncated=None, done=None):
        terminated = bool(terminated) or (self.terminate_on_success and self._success())
        return super().read_done(terminated=terminated, truncated=bool(truncated), done=None)

    def _reset(self, tensordict: TensorDictBase | None = None, *, state: Any = None, **kwargs: Any) -> TensorDictBase:
        out = super()._reset(tensordict, **kwargs)
        if state is None:
            return out
        state = state.detach().cpu().numpy() if isinstance(state, torch.Tensor) else np.asarray(state)
        physics = self.physics
        with physics.reset_context():
            physics.set_state(state.astype(np.float64))
        # dm_control's observables read the physics through the updater
        self._env._observation_updater.reset(self._env._physics_proxy, self._env.random_state)
        return out.update(self.read_obs(self._env._observation_updater.get_observation()))


def make_jaco_env(
    name: str,
    num_envs: int = 1,
    *,
    obs_mode: str = "low_dim",
    horizon: int | None = None,
    reward: str = "sparse",
    seed: int | None = None,
    parallel: bool = False,
    image_size: int = 84,
    device: str | torch.device = "cpu",
    terminate_on_success: bool = True,
    **unused: Any,
) -> TransformedEnv:
    """[`make_env`][manipagents.envs.torchrl_env.make_env] for `"jaco/<task>"` names.

    `obs_mode="low_dim"` picks the `_features` variant and `"image"` the
    `_vision` one when the name has no suffix. dm_control fixes the camera at 84x84.
    Episodes last dm_control's 250 steps unless `horizon` is shorter (the horizon table,
    [`default_horizon`][manipagents.envs.default_horizon]).
    """
    if unused:
        raise TypeError(f"unexpected arguments for a Jaco task: {sorted(unused)}")
    if image_size != 84:
        raise ValueError("dm_control's Jaco tasks render 84x84 images only")
    dm_name, base_task = _split_name(name, obs_mode)
    create = functools.partial(
        JacoEnv, f"jaco/{dm_name}", reward=reward, terminate_on_success=terminate_on_success, device=device
    )
    horizon = default_horizon(f"jaco/{base_task}") if horizon is None else horizon
    return wrap_env(create, num_envs, horizon=horizon, seed=seed, parallel=parallel, device=device)


class JacoDemonstrator:
    """Scripted Jaco operator: Jacobian-based velocity control of the pinch site.

    The joint velocities solve `J(q) qdot = [v; w]` by damped least squares, where
    `J` is the pinch site's 6x6 Jacobian over the arm joints (computed on a private
    copy of the arm model at the observed joint angles), `v` a capped proportional
    step towards the phase target and `w` turns the hand to point down with its fingers
    closing across the brick's short side. Phases: above the brick, down to it, close the
    fingers (holding still until they stop), lift; a brick left behind starts a new
    attempt. The profile sets the hand speed (`speed` 0.01 m/step is 0.25 m/s) and the
    aiming error. Only `lift_brick` is scripted.

    Observation-only: it reads `robot0_joint_pos_sin/cos`, `robot0_eef_pos`,
    `robot0_eef_quat`, `robot0_gripper_qvel` and `object` (so the `_features`
    variants). `act` returns a 9-D float32 action.
    """

    def __init__(self, task: str, profile: OperatorProfile, seed: int | None = None) -> None:
        from dm_control import manipulation

        dm_name, self.base_task = _split_name(task, "low_dim")
        if self.base_task != "lift_brick":
            raise NotImplementedError(f"the scripted Jaco demonstrator handles lift_brick only, not {task!r}")
        self.profile = profile
        self.rng = np.random.default_rng(seed)
        env = manipulation.load(dm_name, seed=0)
        self._physics = env.physics
        self._model = self._physics.model.ptr
        self._data = self._physics.data.ptr
        self._site = self._physics.model.name2id(_HAND + "pinchsite", "site")
        arm = [self._physics.model.name2id(f"jaco_arm/joint_{i}", "joint") for i in range(1, 7)]
        self._qpos = np.array([self._model.jnt_qposadr[j] for j in arm])
        self._dofs = np.array([self._model.jnt_dofadr[j] for j in arm])
        spec = env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.done = False

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.done = False
        self.failures = 0
        self._start_attempt()

    def _start_attempt(self) -> None:
        self._phase = "approach"
        self._steps = 0
        self._yaw: float | None = None
        self._aim = self.rng.normal(0.0, self.profile.aim_error, 3)

    # ------------------------------------------------------------------ kinematics
    def _jacobian(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        angles = np.arctan2(np.asarray(obs["robot0_joint_pos_sin"]), np.asarray(obs["robot0_joint_pos_cos"]))
        self._data.qpos[self._qpos] = angles
        mujoco.mj_kinematics(self._model, self._data)
        mujoco.mj_comPos(self._model, self._data)
        jacp = np.zeros((3, self._model.nv))
        jacr = np.zeros((3, self._model.nv))
        mujoco.mj_jacSite(self._model, self._data, jacp, jacr, self._site)
        return np.vstack([jacp[:, self._dofs], jacr[:, self._dofs]])

    def _targets(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        obj = np.asarray(obs["object"], dtype=np.float64)
        brick, brick_quat = obj[:3], xyzw_to_wxyz(obj[3:7])
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if self._yaw is None:
            self._yaw = yaw_of(brick_quat)
        yaw = self._yaw
        grip = brick + self._aim
        finger_speed = float(np.max(np.abs(obs["robot0_gripper_qvel"])))
        phase = self._phase
        self._steps += 1
        if phase == "approach":
            target = grip + np.array([0.0, 0.0, 0.08])
            if np.linalg.norm(target - eef) < 0.01:
                self._phase, self._steps = "descend", 0
        elif phase == "descend":
            target = grip
            if np.linalg.norm(target - eef) < 0.008:
                self._phase, self._steps, self._hold = "close", 0, eef.copy()
        elif phase == "close":
            target = self._hold  # keep still while the fingers close (they nudge the brick)
            if self._steps > 5 and finger_speed < 0.05:  # the fingers have closed on the brick
                self._phase, self._steps = "lift", 0
        else:  # lift (and hold); the brick staying behind means a missed grasp: retry
            target = np.array([eef[0], eef[1], _JACO_LIFT_TO])
            if eef[2] - brick[2] > 0.06:
                self.failures += 1
                self._start_attempt()
        return target, yaw

    # ------------------------------------------------------------------ acting
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        target, yaw = self._targets(obs)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        v = 0.5 * (target - eef) / 0.04  # m/s to close half the gap in one 40 ms step
        speed = float(np.linalg.norm(v))
        max_speed = 25.0 * self.profile.speed
        if speed > max_speed:
            v *= max_speed / speed
        # hand pointing down (pinch site z axis along -z), fingers across the brick's short side
        desired = quat_mul(yaw_quat(yaw), np.array([0.0, 1.0, 0.0, 0.0]))
        current = xyzw_to_wxyz(obs["robot0_eef_quat"])
        w = 2.0 * quat_to_rotvec(_closest(quat_mul(desired, quat_conj(current)), np.pi))
        jac = self._jacobian(obs)
        twist = np.concatenate([v, w])
        qdot = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), twist)
        fingers = self._high[6:] if self._phase in ("close", "lift") else self._low[6:]
        action = np.concatenate([qdot, fingers])
        return np.clip(action, self._low, self._high).astype(np.float32)


def _closest(q: np.ndarray, period: float) -> np.ndarray:
    """Among rotations by multiples of `period` about z, the error quaternion of least angle."""
    best, best_angle = q, np.inf
    for k in range(int(round(2 * np.pi / period))):
        candidate = quat_mul(yaw_quat(k * period), q) if k else q
        angle = float(np.linalg.norm(quat_to_rotvec(candidate)))
        if angle < best_angle:
            best, best_angle = candidate, angle
    return best
