"""Per-episode domain randomisation of MuJoCo tasks (Zhu et al. 2018, Sec. IV-A and App. B).

Zhu et al. vary, per episode and uniformly within preset ranges, the shade of the
arm, the colour of the table top, the position and direction of the light, the
camera pose, the arm dynamics (friction, damping, armature, actuator gains) and
the properties of the object (colour, mass, size, friction). The paper gives no
numbers; the defaults of `DomainRandomizationConfig` are moderate ranges
of our own.

Design: the MuJoCo model lives in the simulator process (a `ParallelEnv` worker),
not in the TensorDict, so the randomisation runs next to the model, changing it
*before* each reset so that the first observation of an episode is already
randomised:

* `DomainRandomizer` does the work on a `mujoco.MjModel` with its own
  seeded generator; an env calls `randomize` before
  resetting and `seed` from its seeding method;
* `DomainRandomization` is the gymnasium wrapper doing exactly that for any
  env exposing `unwrapped.model`/`unwrapped.data` (seeded by `reset(seed=...)`,
  which TorchRL's `GymEnv.set_seed` calls). Build it inside each sub-env's
  constructor so that it runs in the worker that owns the model.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

__all__ = ["DomainRandomization", "DomainRandomizationConfig", "DomainRandomizer"]

Range = tuple[float, float]
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
_SEED_SALT = 0x5EED_D0A1  # decorrelates this stream from the wrapped env's own `np_random`


@dataclass(frozen=True)
class DomainRandomizationConfig:
    """What to randomise and how much; `None` leaves a factor at its nominal value.

    Colour and pose entries are half-widths of uniform additive jitter; dynamics
    entries `(low, high)` bound a uniform multiplicative scale of the nominal value.
    Parts of the model are found by name (regular expressions, `re.search`).

    Attributes:
        table_rgb: per-channel jitter of the table colour (one draw for all table geoms).
        robot_shade: jitter of the robot's shade of grey (one offset on all channels
            and all robot geoms, App. B).
        object_rgb: per-channel jitter of each object's colour.
        light_pos: per-axis jitter of every light's position (metres).
        light_dir: per-axis jitter of every light's direction (renormalised).
        camera_pos: per-axis jitter of the selected cameras' positions (metres).
        camera_rot: largest rotation (radians, random axis) of the selected cameras.
        friction: scale of the sliding friction of every robot and object geom.
        damping, armature: scales of every robot joint's damping and armature
            (free joints excluded).
        actuator_gain: scale of every actuator's gain (`gainprm[0]` and the
            `biasprm[1:3]` feedback terms together, so position servos stay servos).
        object_mass: scale of each object's mass (and inertia).
        object_size: scale of each object's geoms (sizes, offsets, bounds; inertia
            follows). Primitive geoms only.
        table_geoms: geoms coloured as the table.
        robot_bodies: bodies that start the robot's subtrees.
        object_bodies: object bodies; `None` means every body with a free joint
            outside the robot.
        cameras: cameras whose pose is jittered.
    """

    table_rgb: float | None = 0.15
    robot_shade: float | None = 0.2
    object_rgb: float | None = 0.15
    light_pos: float | None = 0.5
    light_dir: float | None = 0.3
    camera_pos: float | None = 0.02
    camera_rot: float | None = 0.05
    friction: Range | None = (0.7, 1.3)
    damping: Range | None = (0.7, 1.3)
    armature: Range | None = (0.7, 1.3)
    actuator_gain: Range | None = (0.8, 1.2)
    object_mass: Range | None = (0.8, 1.2)
    object_size: Range | None = (0.9, 1.1)
    table_geoms: str = r"^table"
    robot_bodies: str = r"^(hand|finger|gripper|robot)"
    object_bodies: str | None = None
    cameras: str = r"^agentview$"

    def __post_init__(self) -> None:
        for name in _JITTERS:
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"DomainRandomizationConfig.{name} must be >= 0 or None, got {value}.")
        for name in _SCALES:
            value = getattr(self, name)
            if value is not None and not (len(value) == 2 and 0 < value[0] <= value[1]):
                raise ValueError(
                    f"DomainRandomizationConfig.{name} must be (low, high) with 0 < low <= high, got {value}."
                )

    @classmethod
    def disabled(cls, **overrides) -> DomainRandomizationConfig:
        """A config that randomises nothing except the given entries."""
        return cls(**{**{name: None for name in _JITTERS + _SCALES}, **overrides})


_JITTERS = ("table_rgb", "robot_shade", "object_rgb", "light_pos", "light_dir", "camera_pos", "camera_rot")
_SCALES = ("friction", "damping", "armature", "actuator_gain", "object_mass", "object_size")


def _names(model: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, obj, i) or "" for i in range(count)]


class DomainRandomizer:
    """Apply a `DomainRandomizationConfig` to a MuJoCo model, always from the nominal values.

    The nominal values are copied at construction; `randomize` restores them
    and applies a fresh sample, so variations never compound across episodes.

    Args:
        model: the task's `mujoco.MjModel` (modified in place).
        data: its `mujoco.MjData`, used to recompute the model's derived constants.
        config: ranges and name patterns.
        seed: seed of the randomiser's generator (see `seed`).

    Examples:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string(
        ...     '<mujoco><worldbody><geom name="table_top" type="box" size="1 1 .1"/>'
        ...     '<body name="cube"><freejoint/><geom type="box" size=".02 .02 .02"/></body>'
        ...     '</worldbody></mujoco>')
        >>> config = DomainRandomizationConfig.disabled(table_rgb=0.1, object_size=(0.9, 1.1))
        >>> randomizer = DomainRandomizer(model, mujoco.MjData(model), config, seed=0)
        >>> sample = randomizer.randomize()  # before each reset of the env
        >>> sorted(sample), bool(0.9 <= sample["object_size"][0] <= 1.1)
        (['object_size', 'table_rgb'], True)
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        config: DomainRandomizationConfig,
        seed: int | None = None,
    ) -> None:
        self.model, self.data, self.config = model, data, config
        self.seed(seed)
        self._find_parts()
        self._nominal = {
            name: getattr(model, name).copy()
            for name in (
                "geom_rgba",
                "geom_friction",
                "geom_size",
                "geom_pos",
                "geom_rbound",
                "geom_aabb",
                "light_pos",
                "light_dir",
                "cam_pos",
                "cam_quat",
                "dof_damping",
                "dof_armature",
                "actuator_gainprm",
                "actuator_biasprm",
                "body_mass",
                "body_inertia",
            )
        }
        # rendered colour: a geom's material wins while the geom keeps MuJoCo's default rgba
        rgba = model.geom_rgba.copy()
        uses_material = (model.geom_matid >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=1)
        rgba[uses_material] = model.mat_rgba[model.geom_matid[uses_material]]
        self._nominal_colour = rgba

    def seed(self, seed: int | None) -> None:
        """Restart the generator; `None` seeds it from fresh OS entropy."""
        self._rng = np.random.default_rng(None if seed is None else [seed, _SEED_SALT])

    def _find_parts(self) -> None:
        model, config = self.model, self.config
        geom_names = _names(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
        body_names = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
        camera_names = _names(model, mujoco.mjtObj.mjOBJ_CAMERA, model.ncam)

        in_robot = np.zeros(model.nbody, dtype=bool)
        for body in range(1, model.nbody):  # parents come before their children
            in_robot[body] = (
                bool(re.search(config.robot_bodies, body_names[body])) or in_robot[model.body_parentid[body]]
            )
        free = model.jnt_type == mujoco.mjtJoint.mjJNT_FREE
        if config.object_bodies is None:
            objects = sorted(
                {int(b) for b in model.jnt_bodyid[free]} - set(np.flatnonzero(in_robot).tolist())
            )
        else:
            objects = [b for b in range(1, model.nbody) if re.search(config.object_bodies, body_names[b])]

        self.table_geoms = np.array(
            [g for g, n in enumerate(geom_names) if re.search(config.table_geoms, n)], dtype=int
        )
        self.robot_geoms = np.flatnonzero(in_robot[model.geom_bodyid])
        self.object_bodies = np.array(objects, dtype=int)
        self.object_geoms = [np.flatnonzero(model.geom_bodyid == b) for b in self.object_bodies]
        robot_joint = in_robot[model.jnt_bodyid] & ~free
        self.robot_dofs = np.flatnonzero(robot_joint[model.dof_jntid])
        self.cameras = np.array(
            [c for c, n in enumerate(camera_names) if re.search(config.cameras, n)], dtype=int
        )

        wanted = {
            "table_geoms": (config.table_rgb, self.table_geoms),
            "robot_bodies": (config.robot_shade, config.damping, config.armature, self.robot_geoms),
            "object_bodies": (config.object_rgb, config.object_mass, config.object_size, self.object_bodies),
        }
        for field, (*factors, found) in wanted.items():
            if any(f is not None for f in factors) and len(found) == 0:
                raise ValueError(
                    f"DomainRandomization: {field}={getattr(config, field)!r} matches nothing in the model "
                    f"(bodies: {body_names}, geoms: {geom_names}); adjust the pattern or disable that factor."
                )
        if config.object_size is not None:
            for body, geoms in zip(self.object_bodies, self.object_geoms):
                if np.any(model.geom_type[geoms] == mujoco.mjtGeom.mjGEOM_MESH):
                    raise ValueError(
                        f"DomainRandomization: object {body_names[body]!r} has mesh geoms, which cannot be "
                        "resized; set object_size=None."
                    )

    def restore(self) -> None:
        """Put every randomised field back to its nominal value (overwrites `data`, like a reset)."""
        self._write_nominal()
        mujoco.mj_setConst(self.model, self.data)

    def _write_nominal(self) -> None:
        for name, value in self._nominal.items():
            getattr(self.model, name)[:] = value

    def randomize(self) -> dict[str, np.ndarray]:
        """Apply a fresh sample to the nominal model and return the sampled factors.

        Call it before resetting the env: recomputing the model's derived constants
        (`mujoco.mj_setConst`) overwrites `data`.
        """
        self._write_nominal()
        model, config, nominal, rng = self.model, self.config, self._nominal, self._rng
        sample: dict[str, np.ndarray] = {}

        def jitter(width: float, shape) -> np.ndarray:
            return rng.uniform(-width, width, size=shape)

        def scale(bounds: Range, shape) -> np.ndarray:
            return rng.uniform(bounds[0], bounds[1], size=shape)

        colour = self._nominal_colour
        if config.table_rgb is not None:
            sample["table_rgb"] = jitter(config.table_rgb, 3)
            model.geom_rgba[self.table_geoms, :3] = np.clip(
                colour[self.table_geoms, :3] + sample["table_rgb"], 0, 1
            )
        if config.robot_shade is not None:
            sample["robot_shade"] = jitter(config.robot_shade, 1)
            model.geom_rgba[self.robot_geoms, :3] = np.clip(
                colour[self.robot_geoms, :3] + sample["robot_shade"], 0, 1
            )
        if config.object_rgb is not None:
            sample["object_rgb"] = jitter(config.object_rgb, (len(self.object_bodies), 3))
            for geoms, offset in zip(self.object_geoms, sample["object_rgb"]):
                model.geom_rgba[geoms, :3] = np.clip(colour[geoms, :3] + offset, 0, 1)
        if config.light_pos is not None:
            sample["light_pos"] = jitter(config.light_pos, (model.nlight, 3))
            model.light_pos[:] = nominal["light_pos"] + sample["light_pos"]
        if config.light_dir is not None:
            sample["light_dir"] = jitter(config.light_dir, (model.nlight, 3))
            direction = nominal["light_dir"] + sample["light_dir"]
            model.light_dir[:] = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
        if config.camera_pos is not None:
            sample["camera_pos"] = jitter(config.camera_pos, (len(self.cameras), 3))
            model.cam_pos[self.cameras] = nominal["cam_pos"][self.cameras] + sample["camera_pos"]
        if config.camera_rot is not None:
            axes = rng.normal(size=(len(self.cameras), 3))
            angles = rng.uniform(0, config.camera_rot, size=len(self.cameras))
            sample["camera_rot"] = angles
            for camera, axis, angle in zip(self.cameras, axes, angles):
                turn = np.zeros(4)
                mujoco.mju_axisAngle2Quat(turn, axis / np.linalg.norm(axis), angle)
                mujoco.mju_mulQuat(model.cam_quat[camera], turn, nominal["cam_quat"][camera])
        if config.friction is not None:
            geoms = np.concatenate([self.robot_geoms, *self.object_geoms]).astype(int)
            sample["friction"] = scale(config.friction, len(geoms))
            model.geom_friction[geoms, 0] = nominal["geom_friction"][geoms, 0] * sample["friction"]
        if config.damping is not None:
            sample["damping"] = scale(config.damping, len(self.robot_dofs))
            model.dof_damping[self.robot_dofs] = nominal["dof_damping"][self.robot_dofs] * sample["damping"]
        if config.armature is not None:
            sample["armature"] = scale(config.armature, len(self.robot_dofs))
            model.dof_armature[self.robot_dofs] = (
                nominal["dof_armature"][self.robot_dofs] * sample["armature"]
            )
        if config.actuator_gain is not None:
            sample["actuator_gain"] = gain = scale(config.actuator_gain, model.nu)
            model.actuator_gainprm[:, 0] = nominal["actuator_gainprm"][:, 0] * gain
            model.actuator_biasprm[:, 1:3] = nominal["actuator_biasprm"][:, 1:3] * gain[:, None]
        mass = size = np.ones(len(self.object_bodies))
        if config.object_mass is not None:
            sample["object_mass"] = mass = scale(config.object_mass, len(self.object_bodies))
        if config.object_size is not None:
            sample["object_size"] = size = scale(config.object_size, len(self.object_bodies))
        for body, geoms, m, s in zip(self.object_bodies, self.object_geoms, mass, size):
            model.body_mass[body] = nominal["body_mass"][body] * m
            model.body_inertia[body] = nominal["body_inertia"][body] * m * s**2
            for name in ("geom_size", "geom_pos", "geom_rbound", "geom_aabb"):
                getattr(model, name)[geoms] = nominal[name][geoms] * s
        mujoco.mj_setConst(model, self.data)
        return sample


class DomainRandomization(gym.Wrapper):
    """Gymnasium wrapper that re-samples a `DomainRandomizer` before every reset.

    The wrapped env must expose `unwrapped.model` (`mujoco.MjModel`) and
    `unwrapped.data` (`mujoco.MjData`), as our tasks
    ([`ManipulationEnv`][manipagents.envs.base.ManipulationEnv]) do. `reset(seed=s)` seeds the
    randomisation stream (derived from `s`, independent of the env's own
    `np_random`); later resets continue it. The sampled factors are returned in
    `info["domain_randomization"]`.

    Examples:
        >>> from manipagents.envs import Lift
        >>> env = DomainRandomization(Lift(), DomainRandomizationConfig())
        >>> obs, info = env.reset(seed=0)
        >>> bool(0.8 <= info["domain_randomization"]["object_mass"][0] <= 1.2)
        True
    """

    def __init__(self, env: gym.Env, config: DomainRandomizationConfig | None = None) -> None:
        super().__init__(env)
        base = env.unwrapped
        model, data = getattr(base, "model", None), getattr(base, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise TypeError(
                "DomainRandomization needs an env whose unwrapped object exposes `model` (mujoco.MjModel) "
                f"and `data` (mujoco.MjData); {type(base).__name__} does not."
            )
        self.randomizer = DomainRandomizer(model, data, config or DomainRandomizationConfig())

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.randomizer.seed(seed)
        sample = self.randomizer.randomize()
        observation, info = self.env.reset(seed=seed, options=options)
        return observation, {**info, "domain_randomization": sample}
