"""DomainRandomization: ranges around the nominal model, no compounding, seeding, our tasks."""

import mujoco
import numpy as np
import pytest
from torchrl.envs import GymWrapper, SerialEnv

from manipagents.envs import Lift
from manipagents.envs.transforms import DomainRandomization, DomainRandomizationConfig, DomainRandomizer

SCENE = """
<mujoco>
  <asset><material name="wood" rgba="0.6 0.4 0.2 1"/></asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <camera name="agentview" pos="1 0 1" xyaxes="0 1 0 -0.7 0 0.7"/>
    <camera name="side" pos="0 1 1" xyaxes="-1 0 0 0 -0.7 0.7"/>
    <geom name="table_top" type="box" size="0.5 0.5 0.02" material="wood"/>
    <body name="hand" pos="0 0 0.5">
      <joint name="slide" type="slide" axis="0 0 1" damping="4" armature="0.02"/>
      <geom name="palm" type="box" size="0.03 0.03 0.01" rgba="0.5 0.5 0.5 1"/>
      <body name="finger">
        <joint name="finger" type="slide" axis="0 1 0" damping="2" armature="0.01"/>
        <geom name="finger" type="box" pos="0 0.02 -0.02" size="0.005 0.005 0.02" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
    <body name="cube" pos="0.1 0 0.05">
      <freejoint/>
      <geom name="cube_a" type="box" size="0.02 0.02 0.02" rgba="0.8 0.1 0.1 1" mass="0.1"/>
      <geom name="cube_b" type="sphere" pos="0 0 0.03" size="0.01" rgba="0.8 0.1 0.1 1" mass="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <position name="lift" joint="slide" kp="100" kv="5"/>
    <motor name="squeeze" joint="finger" gear="2"/>
  </actuator>
</mujoco>
"""
CONFIG = DomainRandomizationConfig()


def scene():
    model = mujoco.MjModel.from_xml_string(SCENE)
    return model, mujoco.MjData(model)


def fields(model):
    names = (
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
    return {name: getattr(model, name).copy() for name in names}


def test_parts_are_found_by_name_in_the_model():
    model, data = scene()
    randomizer = DomainRandomizer(model, data, CONFIG)

    def geom(name):
        return model.geom(name).id

    assert randomizer.table_geoms.tolist() == [geom("table_top")]
    assert sorted(randomizer.robot_geoms.tolist()) == sorted([geom("palm"), geom("finger")])
    assert randomizer.object_bodies.tolist() == [model.body("cube").id]
    assert randomizer.robot_dofs.tolist() == [model.joint("slide").dofadr[0], model.joint("finger").dofadr[0]]
    assert randomizer.cameras.tolist() == [model.camera("agentview").id]


def test_every_factor_stays_in_its_range_around_the_nominal_model_and_never_compounds():
    model, data = scene()
    nominal = fields(model)
    randomizer = DomainRandomizer(model, data, CONFIG, seed=0)
    cube = model.body("cube").id
    cube_geoms = [model.geom("cube_a").id, model.geom("cube_b").id]
    table, palm, finger = (model.geom(n).id for n in ("table_top", "palm", "finger"))
    scales = {name: [] for name in ("damping", "gain", "mass", "size")}
    for _ in range(200):
        sample = randomizer.randomize()
        # colours: the table's nominal colour is its material's, the robot moves by one shade
        assert np.all(np.abs(model.geom_rgba[table, :3] - model.mat_rgba[0, :3]) <= CONFIG.table_rgb + 1e-6)
        shade = model.geom_rgba[[palm, finger], :3] - nominal["geom_rgba"][[palm, finger], :3]
        assert np.allclose(shade, shade[0, 0], atol=1e-6) and abs(shade[0, 0]) <= CONFIG.robot_shade + 1e-6
        assert np.all(
            np.abs(model.geom_rgba[cube_geoms, :3] - nominal["geom_rgba"][cube_geoms, :3])
            <= CONFIG.object_rgb + 1e-6
        )
        # light and camera poses
        assert np.all(np.abs(model.light_pos - nominal["light_pos"]) <= CONFIG.light_pos + 1e-9)
        assert np.allclose(np.linalg.norm(model.light_dir, axis=-1), 1)
        agent, side = model.camera("agentview").id, model.camera("side").id
        assert np.all(np.abs(model.cam_pos[agent] - nominal["cam_pos"][agent]) <= CONFIG.camera_pos + 1e-9)
        cosine = abs(np.dot(model.cam_quat[agent], nominal["cam_quat"][agent]))
        assert 2 * np.arccos(min(cosine, 1.0)) <= CONFIG.camera_rot + 1e-6
        assert np.array_equal(model.cam_pos[side], nominal["cam_pos"][side])
        # dynamics: multiplicative scales of the nominal values
        dofs = randomizer.robot_dofs
        damping = model.dof_damping[dofs] / nominal["dof_damping"][dofs]
        assert np.all((0.7 <= damping) & (damping <= 1.3)) and np.allclose(damping, sample["damping"])
        gain = model.actuator_gainprm[:, 0] / nominal["actuator_gainprm"][:, 0]
        assert np.allclose(model.actuator_biasprm[0, 1:3], nominal["actuator_biasprm"][0, 1:3] * gain[0])
        assert model.actuator_biasprm[0, 1] == -model.actuator_gainprm[0, 0]  # still a position servo
        friction = model.geom_friction[:, 0] / nominal["geom_friction"][:, 0]
        assert np.all((0.7 <= friction) & (friction <= 1.3)) and friction[table] == 1.0
        # the object: mass, and geometry scaled as a whole (sizes, offsets, bounds, inertia)
        m, s = sample["object_mass"][0], sample["object_size"][0]
        assert np.isclose(model.body_mass[cube], nominal["body_mass"][cube] * m)
        assert np.allclose(model.body_inertia[cube], nominal["body_inertia"][cube] * m * s**2)
        for name in ("geom_size", "geom_pos", "geom_rbound", "geom_aabb"):
            assert np.allclose(getattr(model, name)[cube_geoms], nominal[name][cube_geoms] * s)
        scales["damping"] += damping.tolist()
        scales["gain"] += gain.tolist()
        scales["mass"].append(m)
        scales["size"].append(s)
    # uniform draws cover their ranges (a bug keeping values at nominal or compounding fails here)
    for name, (low, high) in {
        "damping": (0.7, 1.3),
        "gain": (0.8, 1.2),
        "mass": (0.8, 1.2),
        "size": (0.9, 1.1),
    }.items():
        values = np.array(scales[name])
        width = high - low
        assert values.min() < low + 0.05 * width and values.max() > high - 0.05 * width, name
        assert abs(values.mean() - (low + high) / 2) < 4 * width / np.sqrt(12 * len(values)), name
    randomizer.restore()
    for name, value in fields(model).items():
        assert np.array_equal(value, nominal[name]), name


def test_a_disabled_config_leaves_the_model_untouched():
    model, data = scene()
    nominal = fields(model)
    assert DomainRandomizer(model, data, DomainRandomizationConfig.disabled()).randomize() == {}
    for name, value in fields(model).items():
        assert np.array_equal(value, nominal[name]), name


def test_seeds_reproduce_samples():
    samples = []
    for seed in (5, 5, 6):
        model, data = scene()
        samples.append(DomainRandomizer(model, data, CONFIG, seed=seed).randomize())
    assert all(np.array_equal(samples[0][k], samples[1][k]) for k in samples[0])
    assert not np.array_equal(samples[0]["object_mass"], samples[2]["object_mass"])


def test_bad_configs_are_rejected_early():
    model, data = scene()
    with pytest.raises(ValueError, match="table_geoms"):
        DomainRandomizer(model, data, DomainRandomizationConfig(table_geoms="^desk"))
    with pytest.raises(ValueError, match="friction"):
        DomainRandomizationConfig(friction=(1.2, 0.8))
    with pytest.raises(ValueError, match="light_pos"):
        DomainRandomizationConfig(light_pos=-0.1)
    mesh = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><mesh name="m" vertex="0 0 0 1 0 0 0 1 0 0 0 1"/></asset><worldbody>'
        '<body name="cube"><freejoint/><geom type="mesh" mesh="m"/></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="mesh"):
        DomainRandomizer(
            mesh, mujoco.MjData(mesh), DomainRandomizationConfig.disabled(object_size=(0.9, 1.1))
        )
    with pytest.raises(TypeError, match="mujoco.MjModel"):
        DomainRandomization(__import__("gymnasium").make("CartPole-v1"))


def test_wrapper_on_lift_changes_the_first_frame_and_keeps_physics_stable():
    nominal_frame = Lift(obs_mode="image", image_size=32).reset(seed=0)[0]["agentview_image"]
    env = DomainRandomization(Lift(obs_mode="image", image_size=32))
    frames = []
    for seed in (0, 0, 1):
        obs, info = env.reset(seed=seed)
        frames.append(obs["agentview_image"])
        assert set(info) >= {"success", "stage", "domain_randomization"}
        for _ in range(10):
            obs, *_ = env.step(np.zeros(7))
        assert np.abs(env.unwrapped.data.qvel).max() < 0.1  # the resized cube settles on the table
    assert np.array_equal(frames[0], frames[1]) and not np.array_equal(frames[0], frames[2])
    assert np.abs(frames[0].astype(int) - nominal_frame).mean() > 5


def test_sub_envs_are_randomized_inside_a_batched_torchrl_env_and_seeded_by_set_seed():
    def masses(seed):
        env = SerialEnv(2, lambda: GymWrapper(DomainRandomization(Lift())))
        env.set_seed(seed)
        env.rollout(2)
        out = [e._env.unwrapped.model.body_mass[e._env.unwrapped.model.body("cube").id] for e in env._envs]
        env.close()
        return out

    first, again = masses(3), masses(3)
    assert first == again and first[0] != first[1]
