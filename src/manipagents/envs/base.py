"""Shared MuJoCo machinery of the tabletop tasks: end-effector control, stepping, state, rendering.

The robot is a parallel-jaw gripper driven in end-effector space (no arm): a free hand
body welded to a MuJoCo mocap target (`assets/gripper.xml`). Actions follow robomimic
App. E.1 (robosuite's OSC_POSE delta controller), 7-D in `[-1, 1]` at 20 Hz:

* `a[0:3]`: end-effector translation, `0.05 m` per unit (robosuite's `output_max`);
* `a[3:6]`: rotation in axis-angle form in the world frame, `0.5 rad` per unit, applied
  about the end effector (`q <- exp(a[3:6] * 0.5) * q`);
* `a[6]`: gripper, `-1` fully open, `+1` fully closed (finger targets linear in
  between).

The deltas move the *commanded* end-effector pose (the mocap target), which is kept within
5 cm and 0.5 rad of the measured pose and inside the task's workspace box, so a blocked
gripper never winds up. The weld constraint pulls the hand towards the target during the
25 physics substeps of 2 ms (500 Hz) that make up one control step; the controller needs
no per-substep update, so a step is one `mujoco.mj_step(model, data, nstep=25)` call.

Observations (robomimic names, float32; quaternions scalar-last `(x, y, z, w)`, see
[`manipagents.envs.geometry`][manipagents.envs.geometry]):

* `robot0_eef_pos` [3], `robot0_eef_quat` [4], `robot0_gripper_qpos` [2] (finger
  slide joints, `(+w, -w)` for a half-opening `w`, like the Panda gripper);
* `object` [task specific] in the `"low_dim"` and `"all"` modes;
* `agentview_image` and `robot0_eye_in_hand_image` (H x W x 3 uint8) in the
  `"image"` and `"all"` modes;
* on request (`extra_obs`), the observation-space study extras of robomimic App. E.3:
  `robot0_eef_vel_lin` [3], `robot0_eef_vel_ang` [3], `robot0_gripper_qvel` [2]
  (group `"eef_vel"`) and `robot0_joint_pos_cos` / `robot0_joint_pos_sin` /
  `robot0_joint_vel` [7] (group `"joint"`). The gripper has no arm, so its seven
  "joints" are the generalized coordinates of a virtual Cartesian arm: end-effector
  position relative to the home position (3), orientation relative to the home orientation
  as a rotation vector (3) and finger opening (1);
* on request (group `"privileged"`), `privileged_state` [nq + nv]: the simulator's
  generalized positions and velocities (`qpos`, `qvel`: hand pose and fingers, object
  poses; their velocities), the privileged input of Zhu et al.'s value function
  (Sec. III-B2). It leaves out the mocap target, controls and solver warm start that
  `state` also holds.

`state` is the flat float64 MuJoCo state (time, qpos, qvel, actuator activations, solver
warm start, ctrl, mocap pose): `ManipulationEnv.set_state` restores it exactly, so
stored actions replayed from a stored initial state reproduce the stored episode.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from manipagents.envs.geometry import (
    quat_conj,
    quat_mul,
    quat_to_mat,
    quat_to_rotvec,
    wxyz_to_xyzw,
    yaw_quat,
)
from manipagents.envs.rewards import StagedReward, highest_stage

__all__ = [
    "ManipulationEnv",
    "ASSET_DIR",
    "CAMERAS",
    "OBS_MODES",
    "EXTRA_OBS_GROUPS",
    "PRIVILEGED_STATE",
    "POS_SCALE",
    "ROT_SCALE",
    "CONTROL_FREQ",
    "PHYSICS_SUBSTEPS",
    "FINGER_RANGE",
    "HAND_DOWN",
]

ASSET_DIR = Path(__file__).parent / "assets"
CONTROL_FREQ = 20
PHYSICS_SUBSTEPS = 25  # 25 x 2 ms = one 50 ms control step
POS_SCALE = 0.05
ROT_SCALE = 0.5
MAX_POS_LEAD = 0.05
MAX_ROT_LEAD = 0.5
FINGER_RANGE = 0.04
HAND_DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # (w, x, y, z): approach axis pointing down
CAMERAS = ("agentview", "robot0_eye_in_hand")
OBS_MODES = ("low_dim", "image", "all")
REWARD_MODES = ("sparse", "staged")
PRIVILEGED_STATE = "privileged_state"
EXTRA_OBS_GROUPS = {
    "eef_vel": ("robot0_eef_vel_lin", "robot0_eef_vel_ang", "robot0_gripper_qvel"),
    "joint": ("robot0_joint_pos_cos", "robot0_joint_pos_sin", "robot0_joint_vel"),
    "privileged": (PRIVILEGED_STATE,),
}
# sizes of the extra observations; the privileged state's is the model's nq + nv
_EXTRA_DIMS: dict[str, int | None] = {
    "robot0_eef_vel_lin": 3,
    "robot0_eef_vel_ang": 3,
    "robot0_gripper_qvel": 2,
    "robot0_joint_pos_cos": 7,
    "robot0_joint_pos_sin": 7,
    "robot0_joint_vel": 7,
    PRIVILEGED_STATE: None,
}
_STATE_SPEC = int(
    mujoco.mjtState.mjSTATE_TIME
    | mujoco.mjtState.mjSTATE_QPOS
    | mujoco.mjtState.mjSTATE_QVEL
    | mujoco.mjtState.mjSTATE_ACT
    | mujoco.mjtState.mjSTATE_WARMSTART
    | mujoco.mjtState.mjSTATE_CTRL
    | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)


def _expand_extra_obs(extra_obs: Sequence[str]) -> tuple[str, ...]:
    names: list[str] = []
    for item in extra_obs:
        group = EXTRA_OBS_GROUPS.get(item, (item,))
        for name in group:
            if name not in _EXTRA_DIMS:
                raise ValueError(
                    f"unknown extra observation {name!r}; expected one of "
                    f"{sorted(_EXTRA_DIMS)} or a group in {sorted(EXTRA_OBS_GROUPS)}"
                )
            if name not in names:
                names.append(name)
    return tuple(names)


def _select_headless_gl() -> None:
    """Use EGL when `MUJOCO_GL` is unset and there is no display.

    `mujoco` picks its GL backend when first imported (GLFW by default, which needs a
    display). If something imported `mujoco` before [`manipagents.envs`][manipagents.envs] could set
    `MUJOCO_GL=egl`, switch the backend here, before any context is created.
    """
    if os.environ.get("MUJOCO_GL") or os.environ.get("DISPLAY") or sys.platform != "linux":
        return
    try:
        from mujoco.rendering.classic import gl_context

        if getattr(gl_context.GLContext, "__module__", "") == "mujoco.glfw":
            from mujoco.egl import GLContext

            gl_context.GLContext = GLContext
    except (ImportError, AttributeError, OSError):
        return


class ManipulationEnv(gymnasium.Env):
    """Base class of the MuJoCo tabletop tasks (gymnasium API, Dict observations).

    Args:
        obs_mode: `"low_dim"` (proprioception + `object`), `"image"`
            (proprioception + camera images, robomimic's image agents) or `"all"`.
        reward: `"sparse"` (1 on success, else 0) or `"staged"` (Zhu et al. App. C).
        image_size: height and width of the camera images.
        cameras: camera names rendered in the image modes.
        extra_obs: extra observation names or groups (`"eef_vel"`, `"joint"`,
            `"privileged"`).
        terminate_on_success: end the episode (`terminated=True`) at the first success,
            as robomimic's evaluation does.
        render_mode: `None` or `"rgb_array"` (front camera, `render_size` pixels).

    `info` holds `"success"` (bool) and `"stage"` (int). `reset(options={"state":
    s})` starts the episode from the flat simulator state `s` instead of a random one.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}

    xml_file: ClassVar[str]
    stages: ClassVar[StagedReward]
    object_dim: ClassVar[int]
    task_description: ClassVar[str]
    default_horizon: ClassVar[int] = 400
    home_eef_pos: ClassVar[tuple[float, float, float]] = (-0.1, 0.0, 1.0)
    home_noise: ClassVar[float] = 0.01
    workspace: ClassVar[tuple[tuple[float, ...], tuple[float, ...]]] = (
        (-0.35, -0.35, 0.79),
        (0.35, 0.35, 1.3),
    )
    table_height: ClassVar[float] = 0.8

    def __init__(
        self,
        obs_mode: str = "low_dim",
        reward: str = "sparse",
        *,
        image_size: int = 84,
        cameras: Sequence[str] = CAMERAS,
        extra_obs: Sequence[str] = (),
        terminate_on_success: bool = True,
        render_mode: str | None = None,
        render_size: int = 256,
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if reward not in REWARD_MODES:
            raise ValueError(f"reward must be one of {REWARD_MODES}, got {reward!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.obs_mode = obs_mode
        self.reward_mode = reward
        self.image_size = int(image_size)
        self.cameras = tuple(cameras)
        self.extra_obs = _expand_extra_obs(extra_obs)
        self._kinematic_extras = any(name != PRIVILEGED_STATE for name in self.extra_obs)
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self.render_size = int(render_size)

        self.model = mujoco.MjModel.from_xml_path(str(ASSET_DIR / self.xml_file))
        side = max(self.image_size, self.render_size)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, side)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, side)
        self.data = mujoco.MjData(self.model)
        for cam in self.cameras:
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
                raise ValueError(f"unknown camera {cam!r} in {self.xml_file}; has {CAMERAS}")
        self._renderer: mujoco.Renderer | None = None
        self._render_renderer: mujoco.Renderer | None = None

        m = self.model
        self._hand = m.body("hand").id
        self._eef_site = m.site("grip_site").id
        self._eef_offset = m.site_pos[self._eef_site].copy()
        self._hand_qpos = m.jnt_qposadr[m.joint("hand_free").id]
        self._finger_qpos = np.array(
            [m.jnt_qposadr[m.joint(n).id] for n in ("finger_left", "finger_right")]
        )
        self._finger_dof = np.array(
            [m.jnt_dofadr[m.joint(n).id] for n in ("finger_left", "finger_right")]
        )
        self._finger_masks = tuple(
            self._geom_mask([m.geom(n).id]) for n in ("finger_left", "finger_right")
        )
        self._ws_low = np.asarray(self.workspace[0], dtype=np.float64)
        self._ws_high = np.asarray(self.workspace[1], dtype=np.float64)
        self._state_size = mujoco.mj_stateSize(m, _STATE_SPEC)
        self._vel6 = np.zeros(6)
        self._offset_buf = np.zeros(3)
        self._quat_buf = np.zeros(4)
        self._lead_buf = np.zeros(3)
        self._setup()

        self.action_space = spaces.Box(-1.0, 1.0, shape=(7,), dtype=np.float32)
        self.observation_space = spaces.Dict(self._observation_spaces())
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(self._state_size,), dtype=np.float64)

    # ------------------------------------------------------------------ task hooks
    def _setup(self) -> None:
        """Look up the task's bodies, geoms and joints (called once from `__init__`)."""
        raise NotImplementedError

    def _randomize(self, rng: np.random.Generator) -> None:
        """Place the objects for a new episode (robomimic App. E.1 initial distribution)."""
        raise NotImplementedError

    def _object_obs(self) -> np.ndarray:
        """The task's `object` observation (`object_dim` values)."""
        raise NotImplementedError

    def _stage_conditions(self) -> list[bool]:
        """Conditions of stages `1..n-1` for [`highest_stage`][manipagents.envs.rewards.highest_stage]."""
        raise NotImplementedError

    # ------------------------------------------------------------------ gymnasium API
    def reset(
        self, *, seed: int | None = None, options: Mapping[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        state = (options or {}).get("state")
        if state is not None:
            self.set_state(state)
        else:
            mujoco.mj_resetData(self.model, self.data)
            self._place_hand(self.np_random)
            self._randomize(self.np_random)
            mujoco.mj_forward(self.model, self.data)
        stage = self.stage()
        return self._observation(), {"success": stage == self.stages.success_stage, "stage": stage}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,), got {action.shape}")
        self._apply_action(np.clip(action, -1.0, 1.0))
        mujoco.mj_step(self.model, self.data, nstep=PHYSICS_SUBSTEPS)
        mujoco.mj_forward(self.model, self.data)
        stage = self.stage()
        success = stage == self.stages.success_stage
        reward = self.stages(stage) if self.reward_mode == "staged" else float(success)
        terminated = success and self.terminate_on_success
        return self._observation(), reward, terminated, False, {"success": success, "stage": stage}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._render_renderer is None:
            self._render_renderer = self._make_renderer(self.render_size)
        self._render_renderer.update_scene(self.data, camera="agentview")
        return self._render_renderer.render()

    def close(self) -> None:
        for renderer in (self._renderer, self._render_renderer):
            if renderer is not None:
                renderer.close()
        self._renderer = self._render_renderer = None

    # ------------------------------------------------------------------ state
    @property
    def state_size(self) -> int:
        return self._state_size

    def get_state(self, out: np.ndarray | None = None) -> np.ndarray:
        """Flat float64 simulator state (see module docstring), written into `out` when given
        (a contiguous float64 array of `state_size` values)."""
        state = np.empty(self._state_size) if out is None else out
        mujoco.mj_getState(self.model, self.data, state, _STATE_SPEC)
        return state

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from `get_state` (recomputes derived quantities)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if state.shape != (self._state_size,):
            raise ValueError(
                f"state for {type(self).__name__} must have {self._state_size} values, "
                f"got {state.shape[0]}"
            )
        mujoco.mj_setState(self.model, self.data, state, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)

    def stage(self) -> int:
        """Current stage index (0 = initial, `stages.success_stage` = success)."""
        return highest_stage(self._stage_conditions())

    # ------------------------------------------------------------------ control
    def _place_hand(self, rng: np.random.Generator) -> None:
        eef = np.asarray(self.home_eef_pos) + rng.uniform(-self.home_noise, self.home_noise, 3)
        hand_pos = eef - quat_to_mat(HAND_DOWN) @ self._eef_offset
        d = self.data
        d.qpos[self._hand_qpos : self._hand_qpos + 3] = hand_pos
        d.qpos[self._hand_qpos + 3 : self._hand_qpos + 7] = HAND_DOWN
        d.mocap_pos[0] = hand_pos
        d.mocap_quat[0] = HAND_DOWN
        d.qpos[self._finger_qpos] = (FINGER_RANGE, -FINGER_RANGE)
        d.ctrl[:2] = (FINGER_RANGE, -FINGER_RANGE)

    def _apply_action(self, a: np.ndarray) -> None:
        """Move the mocap target by the action's deltas and set the finger targets.

        Uses MuJoCo's C quaternion routines: this runs once per control step and its
        Python overhead is a visible share of a 25-substep step.
        """
        d, offset, rot = self.data, self._offset_buf, self._quat_buf
        target_quat = d.mocap_quat[0]
        mujoco.mju_rotVecQuat(offset, self._eef_offset, target_quat)
        eef = d.site_xpos[self._eef_site]
        target = d.mocap_pos[0] + offset + POS_SCALE * a[:3]
        np.clip(target, eef - MAX_POS_LEAD, eef + MAX_POS_LEAD, out=target)
        np.clip(target, self._ws_low, self._ws_high, out=target)
        new_quat = target_quat.copy()
        rotvec = ROT_SCALE * a[3:6]
        angle = float(np.sqrt(rotvec @ rotvec))
        if angle > 1e-9:
            mujoco.mju_axisAngle2Quat(rot, rotvec / angle, angle)
            mujoco.mju_mulQuat(new_quat, rot, target_quat)
        hand_quat = d.xquat[self._hand]
        lead = self._lead_buf
        mujoco.mju_subQuat(lead, new_quat, hand_quat)  # hand_quat * exp(lead) = new_quat
        lead_angle = float(np.sqrt(lead @ lead))
        if lead_angle > MAX_ROT_LEAD:
            new_quat[:] = hand_quat
            mujoco.mju_quatIntegrate(new_quat, lead, MAX_ROT_LEAD / lead_angle)
        mujoco.mju_normalize4(new_quat)
        d.mocap_quat[0] = new_quat
        mujoco.mju_rotVecQuat(offset, self._eef_offset, new_quat)
        d.mocap_pos[0] = target - offset
        width = FINGER_RANGE * 0.5 * (1.0 - a[6])
        d.ctrl[0] = width
        d.ctrl[1] = -width

    # ------------------------------------------------------------------ observations
    def _observation_spaces(self) -> dict[str, spaces.Space]:
        def box(n: int) -> spaces.Box:
            return spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)

        obs: dict[str, spaces.Space] = {
            "robot0_eef_pos": box(3),
            "robot0_eef_quat": box(4),
            "robot0_gripper_qpos": box(2),
        }
        if self.obs_mode in ("low_dim", "all"):
            obs["object"] = box(self.object_dim)
        for name in self.extra_obs:
            size = _EXTRA_DIMS[name]
            obs[name] = box(self.model.nq + self.model.nv if size is None else size)
        if self.obs_mode in ("image", "all"):
            shape = (self.image_size, self.image_size, 3)
            for cam in self.cameras:
                obs[f"{cam}_image"] = spaces.Box(0, 255, shape=shape, dtype=np.uint8)
        return obs

    def eef_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured end-effector position and `(w, x, y, z)` orientation (world frame)."""
        return self.data.site_xpos[self._eef_site].copy(), self.data.xquat[self._hand].copy()

    def _observation(self) -> dict[str, np.ndarray]:
        d = self.data
        obs = {
            "robot0_eef_pos": d.site_xpos[self._eef_site].astype(np.float32),
            "robot0_eef_quat": wxyz_to_xyzw(d.xquat[self._hand]).astype(np.float32),
            "robot0_gripper_qpos": d.qpos[self._finger_qpos].astype(np.float32),
        }
        if self.obs_mode != "image":
            obs["object"] = self._object_obs().astype(np.float32)
        if self.extra_obs:
            obs.update(self._extra_observation())
        if self.obs_mode != "low_dim":
            renderer = self._image_renderer()
            for cam in self.cameras:
                renderer.update_scene(d, camera=cam)
                obs[f"{cam}_image"] = renderer.render()
        return obs

    def _extra_observation(self) -> dict[str, np.ndarray]:
        d = self.data
        values = {PRIVILEGED_STATE: np.concatenate([d.qpos, d.qvel])}
        if self._kinematic_extras:
            values.update(self._kinematic_observation())
        return {name: values[name].astype(np.float32) for name in self.extra_obs}

    def _kinematic_observation(self) -> dict[str, np.ndarray]:
        """The end-effector velocity and virtual-joint extras (robomimic App. E.3)."""
        d = self.data
        mujoco.mj_objectVelocity(
            self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._eef_site, self._vel6, 0
        )
        ang, lin = self._vel6[:3], self._vel6[3:]
        finger_qvel = d.qvel[self._finger_dof]
        home_rot = quat_to_rotvec(quat_mul(d.xquat[self._hand], quat_conj(HAND_DOWN)))
        joints = np.concatenate(
            [
                d.site_xpos[self._eef_site] - np.asarray(self.home_eef_pos),
                home_rot,
                [d.qpos[self._finger_qpos[0]] - d.qpos[self._finger_qpos[1]]],
            ]
        )
        joint_vel = np.concatenate([lin, ang, [finger_qvel[0] - finger_qvel[1]]])
        return {
            "robot0_eef_vel_lin": lin,
            "robot0_eef_vel_ang": ang,
            "robot0_gripper_qvel": finger_qvel,
            "robot0_joint_pos_cos": np.cos(joints),
            "robot0_joint_pos_sin": np.sin(joints),
            "robot0_joint_vel": joint_vel,
        }

    def _make_renderer(self, size: int) -> mujoco.Renderer:
        _select_headless_gl()
        try:
            return mujoco.Renderer(self.model, size, size)
        except Exception as err:  # the GL backends raise a variety of types
            backend = os.environ.get("MUJOCO_GL", "<unset>")
            raise RuntimeError(
                f"image observations need an offscreen OpenGL context, which could not be "
                f"created (MUJOCO_GL={backend}): {err}. Install EGL or OSMesa and set "
                "MUJOCO_GL=egl (or osmesa) before importing mujoco, or use obs_mode='low_dim', "
                "which needs no rendering."
            ) from err

    def _image_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = self._make_renderer(self.image_size)
        return self._renderer

    # ------------------------------------------------------------------ helpers for tasks
    def _free_joint_qpos(self, joint: str) -> int:
        return int(self.model.jnt_qposadr[self.model.joint(joint).id])

    def _set_free_pose(self, qpos_adr: int, pos: Sequence[float], yaw: float) -> None:
        self.data.qpos[qpos_adr : qpos_adr + 3] = pos
        self.data.qpos[qpos_adr + 3 : qpos_adr + 7] = yaw_quat(yaw)

    def _geom_mask(self, geoms: Sequence[int]) -> np.ndarray:
        mask = np.zeros(self.model.ngeom, dtype=bool)
        mask[list(geoms)] = True
        return mask

    def _touching(self, mask_a: np.ndarray, mask_b: np.ndarray) -> bool:
        """Whether any active contact joins a geom of `mask_a` to one of `mask_b`."""
        pairs = self.data.contact.geom
        if len(pairs) == 0:
            return False
        g1, g2 = pairs[:, 0], pairs[:, 1]
        return bool(np.any((mask_a[g1] & mask_b[g2]) | (mask_b[g1] & mask_a[g2])))

    def _grasping(self, object_mask: np.ndarray) -> bool:
        """Both fingers touch the object."""
        return all(self._touching(finger, object_mask) for finger in self._finger_masks)

