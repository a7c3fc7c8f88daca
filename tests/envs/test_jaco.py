"""dm_control Jaco tasks through TorchRL's DMControlWrapper, mapped onto our keys."""

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from manipagents.envs import make_env, reset_to_state
from manipagents.envs.demonstrators import make_demonstrator

pytest.importorskip("dm_control", reason="the Jaco tasks need dm_control, a core dependency: reinstall with pip install -e .")


@pytest.fixture(scope="module")
def lift_env():
    return make_env("jaco/lift_brick_features", seed=0)


def test_specs_and_key_mapping(lift_env):
    check_env_specs(lift_env)
    td = lift_env.reset()
    physics = lift_env.base_env.physics
    obs = td["observation"]
    angles = torch.atan2(obs["robot0_joint_pos_sin"], obs["robot0_joint_pos_cos"]).numpy()
    qpos = physics.named.data.qpos[[f"jaco_arm/joint_{i}" for i in range(1, 7)]]
    np.testing.assert_allclose(np.cos(angles - qpos), 1.0, atol=1e-5)  # same angles, modulo 2 pi
    pinch = physics.named.data.site_xpos["jaco_arm/jaco_hand/pinchsite"]
    np.testing.assert_allclose(obs["robot0_eef_pos"].numpy(), pinch, atol=1e-6)
    rmat = physics.named.data.site_xmat["jaco_arm/jaco_hand/pinchsite"].reshape(3, 3)
    x, y, z, w = obs["robot0_eef_quat"].double().numpy()
    # rotation of the quaternion (x, y, z, w) applied to e_z equals the site's z axis
    z_axis = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(z_axis, rmat[:, 2], atol=1e-5)
    np.testing.assert_allclose(obs["object"][7:].numpy(), (obs["robot0_eef_pos"] - obs["object"][:3]).numpy(),
                               atol=1e-6)
    assert lift_env.action_spec.shape == (9,)
    assert td["state"].dtype == torch.float64 and not td["success"].item()


def test_vision_and_stack_variants():
    vision = make_env("jaco/lift_brick", obs_mode="image", seed=0)
    check_env_specs(vision)
    frame = vision.reset()["observation", "images", "agentview"]
    assert frame.shape == (84, 84, 3) and frame.dtype == torch.uint8 and frame.float().std() > 5
    stack = make_env("jaco/stack_2_bricks_features", seed=0)
    check_env_specs(stack)
    obj = stack.reset()["observation", "object"]
    torch.testing.assert_close(obj[20:23], obj[7:10] - obj[:3])  # base brick minus moving brick
    with pytest.raises(ValueError, match="unknown Jaco task"):
        make_env("jaco/pour_liquid")


def test_reset_to_a_stored_state(lift_env):
    start = lift_env.reset()
    lift_env.rollout(8, break_when_any_done=False)
    restored = reset_to_state(lift_env, start["state"])
    torch.testing.assert_close(restored["state"], start["state"])
    torch.testing.assert_close(restored["observation", "robot0_eef_pos"], start["observation", "robot0_eef_pos"])


def test_scripted_jaco_operator_lifts_the_brick():
    env = make_env("jaco/lift_brick_features", seed=1, reward="staged")
    operator = make_demonstrator("jaco/lift_brick", "ph", seed=0)
    successes, rewards = [], set()
    for _ in range(3):
        td = env.reset()
        obs = {k: v.numpy() for k, v in td["observation"].items()}
        operator.reset(obs)
        for _ in range(250):
            td["action"] = torch.as_tensor(operator.act(obs), dtype=torch.float64)
            td = env.step(td)["next"]
            rewards.add(round(td["reward"].item(), 3))
            obs = {k: v.numpy() for k, v in td["observation"].items()}
            if td["done"].item():
                break
        successes.append(td["success"].item())
    assert all(successes)
    assert {0.125, 1.0} <= rewards  # the staged reward passed through "reach" to "lift"
    with pytest.raises(NotImplementedError):
        make_demonstrator("jaco/stack_2_bricks", "ph")
