"""Physics and task logic of the MuJoCo tabletop tasks."""

from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import manipagents.envs.base as base_module
from manipagents.envs import GYM_IDS, Lift, NutAssemblySquare, PickPlaceCan, Stack
from manipagents.envs.base import FINGER_RANGE, HAND_DOWN, POS_SCALE
from manipagents.envs.geometry import relative_pose, wxyz_to_xyzw, yaw_of

TASK_CLASSES = [Lift, PickPlaceCan, NutAssemblySquare, Stack]


def _place(env, joint, pos, quat=(1.0, 0.0, 0.0, 0.0)):
    """Put a free body at a pose and recompute the derived quantities."""
    adr = env.model.jnt_qposadr[env.model.joint(joint).id]
    env.data.qpos[adr : adr + 3] = pos
    env.data.qpos[adr + 3 : adr + 7] = quat
    env.data.qvel[:] = 0
    mujoco.mj_forward(env.model, env.data)


def _body_pos(env, body):
    return env.data.xpos[env.model.body(body).id].copy()


def _settle(env, steps, action=None):
    for _ in range(steps):
        obs, *_ = env.step(np.zeros(7) if action is None else action)
    return obs


# ------------------------------------------------------------------ initial states
@pytest.mark.parametrize(
    "cls, body, low, high",
    [
        (Lift, "cube", (-0.03, -0.03), (0.03, 0.03)),
        (PickPlaceCan, "can", (-0.06, -0.26), (0.06, -0.14)),
        (NutAssemblySquare, "nut", (-0.115, 0.11), (-0.11, 0.225)),
        (Stack, "cubeA", (-0.08, -0.08), (0.08, 0.08)),
    ],
)
def test_reset_randomisation_ranges(cls, body, low, high):
    env = cls()
    xy, yaws = [], []
    for seed in range(40):
        env.reset(seed=seed)
        xy.append(_body_pos(env, body)[:2])
        yaws.append(yaw_of(env.data.xquat[env.model.body(body).id]))
    xy = np.array(xy)
    assert np.all(xy >= np.array(low) - 1e-9) and np.all(xy <= np.array(high) + 1e-9)
    # the draws fill the documented region, not a corner of it
    span = np.array(high) - np.array(low)
    assert np.all(xy.max(0) - xy.min(0) > 0.6 * span)
    assert np.ptp(yaws) > 4.0  # uniformly random rotation about z
    env.reset(seed=3)
    first = env.get_state()
    env.reset(seed=3)
    np.testing.assert_array_equal(env.get_state(), first)


def test_stack_cubes_start_apart_on_the_table():
    env = Stack()
    for seed in range(30):
        env.reset(seed=seed)
        a, b = _body_pos(env, "cubeA"), _body_pos(env, "cubeB")
        assert np.linalg.norm(a[:2] - b[:2]) >= Stack.min_distance
        assert a[2] == pytest.approx(0.82) and b[2] == pytest.approx(0.825)


# ------------------------------------------------------------------ success and stages
def test_lift_success_and_staged_rewards():
    env = Lift(reward="staged")
    env.reset(seed=0)
    assert env.stage() == 0
    cube = _body_pos(env, "cube")
    _place(env, "hand_free", cube + [0.0, 0.0, 0.01 + 0.085], HAND_DOWN)  # grip site 1 cm above
    assert env.stage() == 1 and env.stages(env.stage()) == 0.125
    _place(env, "cube_free", (0.0, 0.0, 0.8 + 0.02 + 0.05))  # 5 cm above the table: lifted
    assert env.stage() == 2
    _, reward, terminated, _, info = env.step(np.zeros(7))
    assert info["success"] and terminated and reward == 1.0
    sparse = Lift(reward="sparse", terminate_on_success=False)
    sparse.reset(seed=0)
    _place(sparse, "cube_free", (0.0, 0.0, 0.9))  # still lifted after falling for one step
    _, reward, terminated, _, info = sparse.step(np.zeros(7))
    assert info["success"] and not terminated and reward == 1.0


def test_can_success_needs_the_target_bin():
    env = PickPlaceCan()
    env.reset(seed=0)
    _place(env, "can_free", (0.0, 0.2, 0.86))  # standing in the target bin
    assert env.stage() == 3
    _place(env, "can_free", (0.0, -0.2, 0.86))  # still in the source bin
    assert env.stage() == 0
    _place(env, "can_free", (0.0, 0.2, 0.95))  # above the target bin, not in it
    assert env.stage() == 2


def test_square_success_needs_the_nut_around_the_peg():
    env = NutAssemblySquare()
    env.reset(seed=0)
    px, py = NutAssemblySquare.peg_position
    _place(env, "nut_free", (px, py, 0.81))
    assert env.stage() == 3
    _place(env, "nut_free", (px + 0.1, py, 0.81))
    assert env.stage() == 0
    _place(env, "nut_free", (px, py, 0.93))  # above the peg top
    assert env.stage() == 2


def test_stack_success_needs_contact_and_release():
    env = Stack(reward="staged")
    env.reset(seed=0)
    b = _body_pos(env, "cubeB")
    _place(env, "cubeA_free", b + [0.0, 0.0, 0.025 + 0.02 - 0.0005])  # resting on B
    assert env.stage() == 3
    _place(env, "cubeA_free", b + [0.0, 0.0, 0.08])  # above B, touching nothing
    assert env.stage() == 2 and env.stages(2) == 0.25


# ------------------------------------------------------------------ control and observations
def test_actions_move_the_end_effector_as_robomimic_deltas():
    env = Lift()
    obs, _ = env.reset(seed=0)
    start = obs["robot0_eef_pos"].astype(np.float64)
    _settle(env, 10, np.array([0.2, -0.1, 0.0, 0, 0, 0, -1]))
    obs = _settle(env, 10)
    np.testing.assert_allclose(obs["robot0_eef_pos"] - start, 10 * POS_SCALE * np.array([0.2, -0.1, 0.0]), atol=0.004)
    yaw0 = yaw_of(env.data.xquat[env._hand])
    _settle(env, 5, np.array([0, 0, 0, 0, 0, 0.2, -1]))  # 0.1 rad per step about world z
    _settle(env, 10)
    assert yaw_of(env.data.xquat[env._hand]) - yaw0 == pytest.approx(0.5, abs=0.02)
    obs = _settle(env, 20, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    np.testing.assert_allclose(obs["robot0_gripper_qpos"], [0, 0], atol=1e-3)
    obs = _settle(env, 20, np.array([0, 0, 0, 0, 0, 0, -1.0]))
    np.testing.assert_allclose(obs["robot0_gripper_qpos"], [FINGER_RANGE, -FINGER_RANGE], atol=1e-3)


def test_a_blocked_gripper_does_not_wind_up():
    env = Lift()
    env.reset(seed=0)
    _settle(env, 30, np.array([0, 0, -1.0, 0, 0, 0, -1]))  # push into the table
    lead = env.data.mocap_pos[0] - env.data.xpos[env._hand]
    assert np.linalg.norm(lead) <= base_module.MAX_POS_LEAD + 1e-6
    obs = _settle(env, 3, np.array([0, 0, 1.0, 0, 0, 0, -1]))
    assert obs["robot0_eef_pos"][2] > 0.83  # moves up at once


def test_object_observations_follow_robomimic_layouts():
    env = PickPlaceCan()
    obs, _ = env.reset(seed=1)
    d = env.data
    can = env.model.body("can").id
    np.testing.assert_allclose(obs["object"][:3], d.xpos[can], atol=1e-6)
    np.testing.assert_allclose(obs["object"][3:7], wxyz_to_xyzw(d.xquat[can]), atol=1e-6)
    rel_pos, rel_quat = relative_pose(d.xpos[can], d.xquat[can], d.site_xpos[env._eef_site], d.xquat[env._hand])
    np.testing.assert_allclose(obs["object"][7:10], rel_pos, atol=1e-6)
    np.testing.assert_allclose(obs["object"][10:], wxyz_to_xyzw(rel_quat), atol=1e-6)
    # the hand points down: its quaternion (x, y, z, w) is a 180 degree turn about x
    np.testing.assert_allclose(np.abs(obs["robot0_eef_quat"]), [1, 0, 0, 0], atol=1e-3)
    lift = Lift()
    obs, _ = lift.reset(seed=0)
    np.testing.assert_allclose(obs["object"][7:], obs["robot0_eef_pos"] - obs["object"][:3], atol=1e-6)
    stack = Stack()
    obs, _ = stack.reset(seed=0)
    o = obs["object"]
    np.testing.assert_allclose(o[20:23], o[7:10] - o[0:3], atol=1e-6)


def test_extra_observations_match_finite_differences():
    env = Lift(extra_obs=("eef_vel", "joint"))
    obs, _ = env.reset(seed=0)
    for _ in range(10):  # reach a steady motion of 0.3 m/s along x and -0.2 m/s along z
        obs, *_ = env.step(np.array([0.3, 0.0, -0.2, 0, 0, 0, -1]))
    before = obs["robot0_eef_pos"].astype(np.float64)
    obs, *_ = env.step(np.array([0.3, 0.0, -0.2, 0, 0, 0, -1]))
    np.testing.assert_allclose((obs["robot0_eef_pos"] - before) / 0.05, [0.3, 0.0, -0.2], atol=0.01)
    # the observed velocity is the instantaneous one: compare with one 2 ms substep
    start = env.data.site_xpos[env._eef_site].copy()
    mujoco.mj_step(env.model, env.data)
    mujoco.mj_forward(env.model, env.data)
    velocity = (env.data.site_xpos[env._eef_site] - start) / env.model.opt.timestep
    np.testing.assert_allclose(obs["robot0_eef_vel_lin"], velocity, atol=0.015)  # decelerating within 2 ms
    assert obs["robot0_joint_pos_cos"].shape == (7,) and obs["robot0_joint_vel"].shape == (7,)
    np.testing.assert_allclose(obs["robot0_joint_pos_cos"] ** 2 + obs["robot0_joint_pos_sin"] ** 2, 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="unknown extra observation"):
        Lift(extra_obs=("robot0_eef_acc",))


def test_state_round_trip_and_deterministic_replay():
    env = Stack()
    env.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.uniform(-1, 1, 7))
    state = env.get_state()
    actions = rng.uniform(-1, 1, (15, 7))
    first = [env.step(a)[0] for a in actions]
    env.reset(seed=99)
    obs, _ = env.reset(options={"state": state})
    np.testing.assert_array_equal(env.get_state(), state)
    second = [env.step(a)[0] for a in actions]
    for a, b in zip(first, second):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="values"):
        env.set_state(state[:-1])


# ------------------------------------------------------------------ gymnasium
@pytest.mark.parametrize("cls", TASK_CLASSES)
def test_gymnasium_env_checker(cls):
    check_env(cls(), skip_render_check=True)


def test_gymnasium_registration_and_image_mode():
    env = gymnasium.make(GYM_IDS["NutAssemblySquare"], obs_mode="all", image_size=64)
    obs, info = env.reset(seed=0)
    assert set(info) == {"success", "stage"}
    assert obs["agentview_image"].shape == (64, 64, 3) and obs["agentview_image"].dtype == np.uint8
    assert not np.array_equal(obs["agentview_image"], obs["robot0_eye_in_hand_image"])
    assert env.spec.max_episode_steps == 400
    check_env(env.unwrapped, skip_render_check=True)
    image = gymnasium.make(GYM_IDS["Lift"], obs_mode="image").unwrapped
    obs, _ = image.reset(seed=0)
    assert "object" not in obs and obs["robot0_eye_in_hand_image"].shape == (84, 84, 3)
    # the wrist camera sees the red cube once the gripper is above it
    def red_pixels(img):
        img = img.astype(int)
        return int(np.sum((img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)))

    far = red_pixels(obs["robot0_eye_in_hand_image"])
    obs = _settle(image, 8, np.array([0.25, 0.0, -0.25, 0, 0, 0, -1]))
    obs = _settle(image, 5)
    assert red_pixels(obs["robot0_eye_in_hand_image"]) > far + 50


def test_missing_gl_backend_gives_a_clear_error(monkeypatch):
    def no_gl(*args, **kwargs):
        raise mujoco.FatalError("no OpenGL context")

    monkeypatch.setattr(base_module.mujoco, "Renderer", no_gl)
    env = Lift(obs_mode="image")
    with pytest.raises(RuntimeError, match="MUJOCO_GL"):
        env.reset(seed=0)
    low_dim = Lift()
    obs, _ = low_dim.reset(seed=0)
    assert "object" in obs


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError, match="obs_mode"):
        Lift(obs_mode="pixels")
    with pytest.raises(ValueError, match="reward"):
        Lift(reward="dense")
    with pytest.raises(ValueError, match="shape"):
        Lift().step(np.zeros(6))


# A known defect of the Lift model, found by a GAIL + PPO policy (docs/algorithms/gail-ppo.md):
# the gripper, turning its wrist while it presses down on the cube, drives the cube 3 cm into the
# table; the contact then ejects it more than 2.5 m upwards, and the lift stage (cube above
# table + 4 cm) counts the flight as a lift. The fixture holds that episode's start state and
# actions, replayed open loop. The test states what a sound model must do and is expected to fail
# until the contact model changes (which changes every collected dataset); not strict, because
# another MuJoCo version may part from this trajectory before the ejection.
CUBE_EJECTION = Path(__file__).parent / "fixtures" / "lift_cube_ejection.npz"


def replay_cube_ejection() -> tuple[float, np.ndarray]:
    """The cube's resting centre height and its centre height after each action of the
    `CUBE_EJECTION` episode, replayed open loop from its start state."""
    episode = np.load(CUBE_EJECTION)
    task = Lift()
    obs, _ = task.reset(options={"state": episode["state"]})
    heights = [task.step(action)[0]["object"][2] for action in episode["actions"]]
    return float(obs["object"][2]), np.asarray(heights)


@pytest.mark.xfail(strict=False, reason="Lift's cube can be pressed into the table and ejected (docs/algorithms/gail-ppo.md)")
def test_pressing_the_cube_into_the_table_does_not_launch_it():
    rest, heights = replay_cube_ejection()
    assert heights.max() < rest + 0.5, f"the cube rose {heights.max() - rest:.2f} m above its resting height"
