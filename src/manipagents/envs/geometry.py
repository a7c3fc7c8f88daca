"""Small quaternion and rotation helpers shared by the tasks and the demonstrators.

MuJoCo stores quaternions scalar-first `(w, x, y, z)`; every quaternion this package
puts in an *observation* is scalar-last `(x, y, z, w)`, the robosuite / robomimic
convention, so datasets converted from robomimic and datasets collected here agree.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
    "quat_mul",
    "quat_conj",
    "quat_to_mat",
    "quat_to_rotvec",
    "rotvec_to_quat",
    "yaw_quat",
    "yaw_of",
    "relative_pose",
]


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder a MuJoCo quaternion `(w, x, y, z)` into `(x, y, z, w)`."""
    return np.asarray(q)[..., [1, 2, 3, 0]]


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder an observation quaternion `(x, y, z, w)` into MuJoCo's `(w, x, y, z)`."""
    return np.asarray(q, dtype=np.float64)[..., [3, 0, 1, 2]]


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product `a * b` of two `(w, x, y, z)` quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse for unit quaternions) of a `(w, x, y, z)` quaternion."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit `(w, x, y, z)` quaternion."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Axis-angle vector `angle * axis` (angle in `[0, pi]`) of a `(w, x, y, z)` quaternion."""
    q = q if q[0] >= 0 else -q
    sin_half = float(np.linalg.norm(q[1:]))
    if sin_half < 1e-12:
        return 2.0 * q[1:]
    return (2.0 * np.arctan2(sin_half, q[0]) / sin_half) * q[1:]


def rotvec_to_quat(v: np.ndarray) -> np.ndarray:
    """`(w, x, y, z)` quaternion of the rotation `exp([v]x)`: angle `|v|` about `v/|v|`."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * np.asarray(v) / angle])


def yaw_quat(yaw: float) -> np.ndarray:
    """`(w, x, y, z)` quaternion of a rotation by `yaw` about the world z axis."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def yaw_of(q: np.ndarray) -> float:
    """Heading of the body x axis in the world xy plane for a `(w, x, y, z)` quaternion."""
    w, x, y, z = q
    return float(np.arctan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z)))


def relative_pose(
    pos: np.ndarray, quat: np.ndarray, frame_pos: np.ndarray, frame_quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pose `(pos, quat)` (world, `wxyz`) expressed in the frame `(frame_pos, frame_quat)`.

    Returns `R_f^T (p - p_f)` and `q_f^-1 * q`, robosuite's `pose_in_A_to_pose_in_B`.
    """
    rel_pos = quat_to_mat(frame_quat).T @ (pos - frame_pos)
    return rel_pos, quat_mul(quat_conj(frame_quat), quat)
