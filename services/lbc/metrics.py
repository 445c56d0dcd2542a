"""The paper's LBC tracking metrics (Experiments, "tracking error metrics").

Per 50 Hz step, for one robot (all angles intrinsic XYZ Euler, as in the paper):

- E_v: ||v_xy - v*_xy||, v_xy the pelvis linear velocity in the yaw-aligned horizontal
  frame (world velocity rotated by minus the pelvis heading), [m/s].
- E_w: |w_z - w*_z|, w_z the pelvis yaw rate in the world frame, [rad/s].
- E_h: |h - h*|, h the torso height (height of the torso_link origin above the floor), [m].
- E_yaw, E_pitch, E_roll: |angle - angle*| of the torso orientation expressed in the pelvis
  heading frame, q~ = q_yaw(q_pelvis)^-1 * q_torso, decomposed as intrinsic XYZ
  (roll, pitch, yaw). Yaw is thus the torso yaw relative to the pelvis and roll/pitch are
  measured against gravity in a frame that turns with the pelvis (the paper's reward terms).
"""

from __future__ import annotations

from typing import Final, NamedTuple

import numpy as np

from common.spatial import heading, quat_to_mat, rot_z, torso_rpy, wrap

METRICS: Final = ("E_v", "E_w", "E_h", "E_yaw", "E_pitch", "E_roll")


class StepErrors(NamedTuple):
    """The six errors of one step (see the module docstring)."""

    E_v: float
    E_w: float
    E_h: float
    E_yaw: float
    E_pitch: float
    E_roll: float


def step_errors(
    cmd: np.ndarray,
    pelvis_quat: np.ndarray,
    lin_vel_world: np.ndarray,
    ang_vel_body: np.ndarray,
    torso_quat: np.ndarray,
    torso_height: float,
) -> StepErrors:
    """Errors of one step; `cmd` is (7,) in Command order (vx, vy, wz, h, roll, pitch, yaw)."""
    r_p = quat_to_mat(pelvis_quat)
    v_h = rot_z(heading(r_p)).T @ np.asarray(lin_vel_world)
    w_world = r_p @ np.asarray(ang_vel_body)
    roll, pitch, yaw = torso_rpy(pelvis_quat, torso_quat)
    return StepErrors(
        E_v=float(np.hypot(v_h[0] - cmd[0], v_h[1] - cmd[1])),
        E_w=float(abs(w_world[2] - cmd[2])),
        E_h=float(abs(torso_height - cmd[3])),
        E_yaw=float(abs(wrap(yaw - cmd[6]))),
        E_pitch=float(abs(wrap(pitch - cmd[5]))),
        E_roll=float(abs(wrap(roll - cmd[4]))),
    )


class Accumulator:
    """Running mean and standard deviation of each metric over steps and robots."""

    def __init__(self) -> None:
        self.n = 0
        self._sum = np.zeros(len(METRICS))
        self._sq = np.zeros(len(METRICS))

    def add(self, e: StepErrors) -> None:
        x = np.array(e)
        self.n += 1
        self._sum += x
        self._sq += x * x

    def mean(self) -> dict[str, float]:
        m = self._sum / max(self.n, 1)
        return {k: float(v) for k, v in zip(METRICS, m, strict=True)}

    def std(self) -> dict[str, float]:
        m = self._sum / max(self.n, 1)
        var = np.maximum(self._sq / max(self.n, 1) - m * m, 0.0)
        return {k: float(v) for k, v in zip(METRICS, np.sqrt(var), strict=True)}


#: torso_link origin (the waist roll/pitch joints) in the waist-yaw frame, from the G1 model.
_TORSO_IN_WAIST_YAW: Final = np.array([-0.0039635, 0.0, 0.044])


def torso_height(base_pos: np.ndarray, base_quat: np.ndarray, waist_yaw: float) -> float:
    """Torso height [m]: world z of the torso_link origin (floor at z = 0)."""
    offset = quat_to_mat(base_quat) @ rot_z(waist_yaw) @ _TORSO_IN_WAIST_YAW
    return float(base_pos[2] + offset[2])
