"""Batched rotation helpers (leading axis = robots), the conventions of services/lbc/metrics.

Quaternions are w x y z; Euler angles are intrinsic XYZ (R = Rx(roll) Ry(pitch) Rz(yaw)).
"""

from __future__ import annotations

import numpy as np


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions -> (N, 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def heading(r: np.ndarray) -> np.ndarray:
    """(N,) yaw of each rotation's x axis projected on the horizontal plane, [rad]."""
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def rot_z(angle: np.ndarray) -> np.ndarray:
    """(N,) angles -> (N, 3, 3) rotations about z."""
    c, s = np.cos(angle), np.sin(angle)
    r = np.zeros(np.shape(angle) + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1] = c, -s, s, c
    r[..., 2, 2] = 1.0
    return r


def xyz_from_mat(r: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 3) intrinsic XYZ (roll, pitch, yaw), pitch in [-pi/2, pi/2]."""
    pitch = np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0))
    roll = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
    yaw = np.arctan2(-r[..., 0, 1], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def torso_rpy(pelvis_quat: np.ndarray, torso_quat: np.ndarray) -> np.ndarray:
    """(N, 3) torso roll, pitch, yaw in the pelvis heading frame, q_yaw(q_p)^-1 * q_t."""
    r_p, r_t = quat_to_mat(pelvis_quat), quat_to_mat(torso_quat)
    r_h = rot_z(heading(r_p))
    return xyz_from_mat(np.swapaxes(r_h, -1, -2) @ r_t)


def to_heading_frame(pelvis_quat: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """(N, 3) world vectors expressed in the pelvis's yaw-aligned horizontal frame."""
    r_h = rot_z(heading(quat_to_mat(pelvis_quat)))
    return np.einsum("nji,nj->ni", r_h, v_world)


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi
