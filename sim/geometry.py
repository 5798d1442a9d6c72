"""Small rotation helpers on numpy arrays, built on MuJoCo's own quaternion functions."""

from __future__ import annotations

import math

import mujoco
import numpy as np


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of target @ current.T: the world-frame rotation taking
    current to target."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    if quat[0] < 0:  # shortest way round
        quat = -quat
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) rotation matrix."""
    angle = float(np.linalg.norm(rotvec))
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    if angle > 1e-12:
        mujoco.mju_axisAngle2Quat(quat, rotvec / angle, angle)
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def clip(x: float, low: float, high: float) -> float:
    """np.clip of one number, the same value (NaN passes), without the ufunc call's overhead."""
    if x > low:
        return x if x < high else high
    if x != x:  # NaN
        return x
    return low if low < high else high


def norm(v: np.ndarray) -> float:
    """np.linalg.norm of a 1-D float vector, the same float (numpy computes it as sqrt(v . v)),
    without its overhead."""
    return math.sqrt(v.dot(v))


def force_norms(wrench: np.ndarray) -> np.ndarray:
    """(A,) norms of the forces of (A, 6) wrenches [f; tau]: np.linalg.norm(wrench[:, :3], axis=1),
    the same floats (numpy computes it as this sum of squares), without its
    per-call Python overhead."""
    force = wrench[:, :3]
    return np.sqrt(np.add.reduce(force * force, axis=1))


def max_force_norm(wrench: np.ndarray) -> float:
    """float(force_norms(wrench).max()): the largest force norm over the arms of (A, 6) wrenches."""
    if wrench.shape == (
        1,
        6,
    ):  # one arm: numpy's sum of three squares, in its order, on Python floats
        x, y, z = wrench[0, :3].tolist()
        return math.sqrt((x * x + y * y) + z * z)
    return float(force_norms(wrench).max())


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# The TCP pointing straight down with the gripper's opening axis along world y.
DOWN = np.diag([1.0, -1.0, -1.0])
