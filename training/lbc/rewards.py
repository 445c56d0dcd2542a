"""Every term of the paper's LBC reward table (appendix, Table "Reward terms"), one pure
function each on a batched state dict, summed with the weights of a `RewardConfig`.

State dict `s` (leading axis N = robots, float64, SI units, world frame unless noted):

    cmd (N,7) vx vy wz h roll pitch yaw        base_quat (N,4) pelvis w x y z
    base_lin_vel_w (N,3)                        base_ang_vel_b (N,3) pelvis frame
    gravity_b (N,3) projected gravity           torso_quat (N,4), torso_height (N,)
    q, dq, ddq (N,15) lower joints               tau (N,15) applied actuator torque
    tau_comp (N,15) PD torque before the clip   tau_max (N,15) nominal effort limits
    action, last_action (N,15) raw outputs      q_default, q_soft_min, q_soft_max (15,)
    contact (N,2) bool feet (left, right)       foot_force (N,2,3) net contact force
    foot_vel (N,2,3)                            t_contact, t_air (N,2) [s]
    foot_pos, knee_pos (N,2,3)                  com (N,3) whole-robot centre of mass
    nonfoot_force (N,B) largest contact force of each non-foot body (against the environment)
    terminated (N,) bool (fallen or unstable; not time-outs)

The total is sum_i w_i * r_i * dt (Isaac Lab's convention: weights are per second), so the
table's weights are used as printed. Sigmas and a few thresholds the paper does not print
are our choices (`RewardConfig`, docs/lbc_training.md).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from common import spatial

State = Mapping[str, np.ndarray]

# Lower-joint groups (BODY_JOINTS[LOWER] order: 6 left leg, 6 right leg, 3 waist).
HIP_PITCH: Final = np.array([0, 6])
HIP_ROLL_YAW: Final = np.array([1, 2, 7, 8])
OTHER_LEG: Final = np.array([0, 3, 4, 5, 6, 9, 10, 11])
ANKLE: Final = np.array([4, 5, 10, 11])
WAIST: Final = np.array([12, 13, 14])

#: The paper's weights, in the table's order.
PAPER_WEIGHTS: Final[dict[str, float]] = {
    # tracking
    "lin_vel": 1.0, "ang_vel": 1.0, "height": 1.0,
    "torso_roll": 1.0, "torso_pitch": 1.5, "torso_yaw": 1.0,
    # regularization
    "energy": -0.001, "action_rate": -0.01, "joint_acc": -2.5e-7, "vertical_vel": -1.0,
    "roll_pitch_rate": -0.10,
    "torque_limit_waist": -100.0, "torque_limit_ankle": -100.0, "torque_limit_hip_pitch": -100.0,
    # contact & gait
    "undesired_contacts": -1.0, "feet_slide": -0.25, "flying": -1.0, "feet_force": -0.003,
    "feet_air_time": 0.15, "feet_stumble": -2.0, "standing_contact": 0.5,
    # stability
    "joint_limits": -2.0, "flat_orientation": -2.0, "feet_distance": -2.0,
    "center_of_gravity": 0.5, "knee_width": 0.5,
    # other
    "joint_deviation_hip": -0.5, "joint_deviation_waist": -0.2, "joint_deviation_legs": -0.02,
    "termination": -200.0,
}  # fmt: skip


@dataclass(frozen=True)
class RewardConfig:
    """Weights (per second, multiplied by dt) and the term parameters.

    sigma_*: tracking widths [m/s, rad/s, m, rad]; torque_frac_*: lambda_g of the torque-limit
    terms (paper: waist 0.9, ankle and hip pitch 0.99); contact_force_thr: F_thr of the
    undesired-contact term [N]; feet_distance_thr: d_thr [m]; moving_thr: the 0.1 that
    separates standing from moving commands.
    """

    weights: Mapping[str, float] = field(default_factory=lambda: dict(PAPER_WEIGHTS))
    dt: float = 0.02
    sigma_v: float = 0.5
    sigma_w: float = 0.5
    sigma_h: float = 0.25
    sigma_roll: float = 0.3
    sigma_pitch: float = 0.3
    sigma_yaw: float = 0.3
    torque_frac_waist: float = 0.9
    torque_frac_ankle: float = 0.99
    torque_frac_hip_pitch: float = 0.99
    contact_force_thr: float = 1.0
    feet_distance_thr: float = 0.2
    knee_width: float = 0.27
    moving_thr: float = 0.1
    air_time_max: float = 0.4
    stand_time: float = 0.5

    def __post_init__(self) -> None:
        unknown = set(self.weights) - set(TERMS)
        if unknown:
            raise ValueError(f"RewardConfig.weights: unknown terms {sorted(unknown)}; "
                             f"valid: {', '.join(TERMS)}")  # fmt: skip
        if self.dt <= 0:
            raise ValueError(f"RewardConfig.dt must be > 0, got {self.dt}")


# -- tracking ---------------------------------------------------------------------------------


def _gauss(err2: np.ndarray, sigma: float) -> np.ndarray:
    return np.exp(-err2 / sigma**2)


def lin_vel(s: State, c: RewardConfig) -> np.ndarray:
    """Planar base velocity in the yaw-aligned frame against (vx*, vy*)."""
    v = spatial.to_heading_frame(s["base_quat"], s["base_lin_vel_w"])[:, :2]
    return _gauss(np.sum((v - s["cmd"][:, :2]) ** 2, axis=1), c.sigma_v)


def ang_vel(s: State, c: RewardConfig) -> np.ndarray:
    """World yaw rate against wz*."""
    wz = np.einsum("nij,nj->ni", spatial.quat_to_mat(s["base_quat"]), s["base_ang_vel_b"])[:, 2]
    return _gauss((wz - s["cmd"][:, 2]) ** 2, c.sigma_w)


def height(s: State, c: RewardConfig) -> np.ndarray:
    """Torso height against h*."""
    return _gauss((s["torso_height"] - s["cmd"][:, 3]) ** 2, c.sigma_h)


def _rpy_err(s: State, axis: int) -> np.ndarray:
    rpy = spatial.torso_rpy(s["base_quat"], s["torso_quat"])
    return spatial.wrap(rpy[:, axis] - s["cmd"][:, 4 + axis])


def torso_roll(s: State, c: RewardConfig) -> np.ndarray:
    return _gauss(_rpy_err(s, 0) ** 2, c.sigma_roll)


def torso_pitch(s: State, c: RewardConfig) -> np.ndarray:
    return _gauss(_rpy_err(s, 1) ** 2, c.sigma_pitch)


def torso_yaw(s: State, c: RewardConfig) -> np.ndarray:
    """Torso yaw relative to the pelvis heading against yaw*."""
    return _gauss(_rpy_err(s, 2) ** 2, c.sigma_yaw)


# -- regularization ---------------------------------------------------------------------------


def energy(s: State, c: RewardConfig) -> np.ndarray:
    return np.linalg.norm(np.abs(s["tau"] * s["dq"]), axis=1)


def action_rate(s: State, c: RewardConfig) -> np.ndarray:
    return np.sum((s["action"] - s["last_action"]) ** 2, axis=1)


def joint_acc(s: State, c: RewardConfig) -> np.ndarray:
    return np.sum(s["ddq"] ** 2, axis=1)


def vertical_vel(s: State, c: RewardConfig) -> np.ndarray:
    """v_z^2 of the pelvis, in the pelvis frame (Isaac Lab's lin_vel_z_l2)."""
    v_b = np.einsum("nji,nj->ni", spatial.quat_to_mat(s["base_quat"]), s["base_lin_vel_w"])
    return v_b[:, 2] ** 2


def roll_pitch_rate(s: State, c: RewardConfig) -> np.ndarray:
    return np.sum(s["base_ang_vel_b"][:, :2] ** 2, axis=1)


def _torque_excess(s: State, joints: np.ndarray, frac: float) -> np.ndarray:
    ratio = np.abs(s["tau_comp"][:, joints]) / s["tau_max"][:, joints]
    return np.sum(np.maximum(ratio - frac, 0.0), axis=1)


def torque_limit_waist(s: State, c: RewardConfig) -> np.ndarray:
    return _torque_excess(s, WAIST, c.torque_frac_waist)


def torque_limit_ankle(s: State, c: RewardConfig) -> np.ndarray:
    return _torque_excess(s, ANKLE, c.torque_frac_ankle)


def torque_limit_hip_pitch(s: State, c: RewardConfig) -> np.ndarray:
    return _torque_excess(s, HIP_PITCH, c.torque_frac_hip_pitch)


# -- contact & gait ---------------------------------------------------------------------------


def _moving(s: State, c: RewardConfig) -> np.ndarray:
    cmd = s["cmd"]
    return np.linalg.norm(cmd[:, :2], axis=1) + np.abs(cmd[:, 2]) > c.moving_thr


def undesired_contacts(s: State, c: RewardConfig) -> np.ndarray:
    """Number of non-foot bodies with a contact force above F_thr (over the control step's
    last physics step; the paper's max over a window of Delta is that window = 1 step)."""
    return np.sum(s["nonfoot_force"] > c.contact_force_thr, axis=1).astype(np.float64)


def feet_slide(s: State, c: RewardConfig) -> np.ndarray:
    speed = np.linalg.norm(s["foot_vel"][:, :, :2], axis=2)
    return np.sum(speed * s["contact"], axis=1)


def flying(s: State, c: RewardConfig) -> np.ndarray:
    return (~np.any(s["contact"], axis=1)).astype(np.float64)


def feet_force(s: State, c: RewardConfig) -> np.ndarray:
    fz = s["foot_force"][:, :, 2]
    agg = np.sqrt(np.sum(fz**2, axis=1))
    return np.clip(np.maximum(agg - 500.0, 0.0), 0.0, 400.0)


def feet_air_time(s: State, c: RewardConfig) -> np.ndarray:
    """min over feet of the current mode's time, capped, in single stance, when moving."""
    contact = s["contact"]
    mode_time = np.where(contact, s["t_contact"], s["t_air"])
    single = np.sum(contact, axis=1) == 1
    r = np.minimum(np.min(mode_time, axis=1), c.air_time_max)
    return r * single * _moving(s, c)


def feet_stumble(s: State, c: RewardConfig) -> np.ndarray:
    f = s["foot_force"]
    fxy = np.linalg.norm(f[:, :, :2], axis=2)
    return np.any(fxy > 5.0 * np.abs(f[:, :, 2]), axis=1).astype(np.float64)


def standing_contact(s: State, c: RewardConfig) -> np.ndarray:
    t = np.min(s["t_contact"], axis=1)
    return np.tanh(t / c.stand_time) * (t > c.stand_time) * ~_moving(s, c)


# -- stability --------------------------------------------------------------------------------


def joint_limits(s: State, c: RewardConfig) -> np.ndarray:
    q = s["q"]
    over = np.maximum(q - s["q_soft_max"], 0.0) + np.maximum(s["q_soft_min"] - q, 0.0)
    return np.sum(over, axis=1)


def flat_orientation(s: State, c: RewardConfig) -> np.ndarray:
    return np.sum(s["gravity_b"][:, :2] ** 2, axis=1)


def feet_distance(s: State, c: RewardConfig) -> np.ndarray:
    d = np.linalg.norm(s["foot_pos"][:, 0] - s["foot_pos"][:, 1], axis=1)
    return np.maximum(c.feet_distance_thr - d, 0.0)


def center_of_gravity(s: State, c: RewardConfig) -> np.ndarray:
    mid = 0.5 * (s["foot_pos"][:, 0, :2] + s["foot_pos"][:, 1, :2])
    return _gauss(np.sum((s["com"][:, :2] - mid) ** 2, axis=1), 0.2)


def knee_width(s: State, c: RewardConfig) -> np.ndarray:
    d = np.linalg.norm(s["knee_pos"][:, 0, :2] - s["knee_pos"][:, 1, :2], axis=1)
    return _gauss((d - c.knee_width) ** 2, 0.1)


# -- other ------------------------------------------------------------------------------------


def _deviation(s: State, joints: np.ndarray) -> np.ndarray:
    return np.sum(np.abs(s["q"][:, joints] - s["q_default"][joints]), axis=1)


def joint_deviation_hip(s: State, c: RewardConfig) -> np.ndarray:
    """Hip roll and hip yaw joints (weight -0.5 in the paper)."""
    return _deviation(s, HIP_ROLL_YAW)


def joint_deviation_waist(s: State, c: RewardConfig) -> np.ndarray:
    return _deviation(s, WAIST)


def joint_deviation_legs(s: State, c: RewardConfig) -> np.ndarray:
    """The remaining leg joints: hip pitch, knee, ankles (weight -0.02)."""
    return _deviation(s, OTHER_LEG)


def termination(s: State, c: RewardConfig) -> np.ndarray:
    return s["terminated"].astype(np.float64)


TERMS: Final[dict[str, Callable[[State, RewardConfig], np.ndarray]]] = {
    name: globals()[name] for name in PAPER_WEIGHTS
}


def compute(s: State, c: RewardConfig) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(total (N,), {term: weighted contribution (N,)}) for the terms with a weight."""
    parts = {name: w * c.dt * TERMS[name](s, c) for name, w in c.weights.items() if w != 0.0}
    total = np.sum(list(parts.values()), axis=0) if parts else np.zeros(len(s["cmd"]))
    return total, parts
