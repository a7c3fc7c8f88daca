"""Quaternion helpers against MuJoCo's own routines; staged-reward tables of Zhu et al."""

import mujoco
import numpy as np
import pytest

from manipagents.envs.geometry import (
    quat_conj,
    quat_mul,
    quat_to_mat,
    quat_to_rotvec,
    relative_pose,
    rotvec_to_quat,
    wxyz_to_xyzw,
    yaw_of,
    yaw_quat,
)
from manipagents.envs.rewards import LIFT_STAGES, PLACE_STAGES, STACK_STAGES, StagedReward, highest_stage


def _random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_quaternion_helpers_match_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = _random_quat(rng), _random_quat(rng)
        expected = np.zeros(4)
        mujoco.mju_mulQuat(expected, a, b)
        np.testing.assert_allclose(quat_mul(a, b), expected, atol=1e-12)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, a)
        np.testing.assert_allclose(quat_to_mat(a), mat.reshape(3, 3), atol=1e-12)
        vel = np.zeros(3)
        mujoco.mju_quat2Vel(vel, a if a[0] >= 0 else -a, 1.0)
        np.testing.assert_allclose(quat_to_rotvec(a), vel, atol=1e-9)
        np.testing.assert_allclose(quat_mul(rotvec_to_quat(quat_to_rotvec(a)), quat_conj(a if a[0] >= 0 else -a)),
                                   [1, 0, 0, 0], atol=1e-9)


def test_conventions_and_relative_pose():
    np.testing.assert_array_equal(wxyz_to_xyzw(np.array([1.0, 2.0, 3.0, 4.0])), [2.0, 3.0, 4.0, 1.0])
    assert yaw_of(yaw_quat(0.7)) == pytest.approx(0.7)
    # an object 10 cm ahead of a frame turned 90 degrees about z sits on the frame's -y axis
    pos, quat = relative_pose(np.array([1.1, 0.0, 0.0]), yaw_quat(np.pi / 2), np.array([1.0, 0.0, 0.0]),
                              yaw_quat(np.pi / 2))
    np.testing.assert_allclose(pos, [0.0, -0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(quat, [1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_staged_rewards_follow_zhu_appendix_c():
    assert LIFT_STAGES.values == (0.0, 0.125, 1.0)
    assert STACK_STAGES.values == (0.0, 0.125, 0.25, 1.0)
    assert PLACE_STAGES.success_stage == 3 and PLACE_STAGES(3) == 1.0
    assert highest_stage([False, False, False]) == 0
    assert highest_stage([True, False, False]) == 1
    # a stacked block counts as stacked even when the gripper no longer reaches it
    assert highest_stage([False, True, True]) == 3
    with pytest.raises(ValueError):
        StagedReward(("a", "b"), (0.0,))
