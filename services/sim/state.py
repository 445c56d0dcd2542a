"""SimState (what the sim publishes each step) and the target-validation counters."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from common import robot
from common.g1.index import RobotIndex

from . import tactile


def _zeros() -> dict[str, int]:
    return {g: 0 for g in ("lower", "upper", "hand_left", "hand_right")}


@dataclass
class TargetStats:
    """Counts of target groups rejected (bad length / non-finite) and clamped (to limits)."""

    rejected: dict[str, int] = field(default_factory=_zeros)
    clamped: dict[str, int] = field(default_factory=_zeros)


@dataclass(frozen=True)
class SimState:
    """One physics step's published state. float64 arrays unless noted; SI units.

    Joints (53) are BODY_JOINTS then HAND_JOINTS: q [rad], dq [rad/s], tau = actuator torque
    at the joint [N m] (0 on the coupled hand joints). Base = pelvis: position [m] and
    quaternion (w, x, y, z) in the world frame, linear velocity in the world frame [m/s],
    angular velocity in the pelvis frame [rad/s], projected gravity (unit gravity direction in
    the pelvis frame; (0, 0, -1) upright); torso_quat: torso_link orientation (w, x, y, z),
    world. Tactile: uint16 raw counts 0..4095, 1062 a hand in
    TACTILE_PATCHES order. Hand force: actuator force of the 6 hand actuators [N m], in
    HAND_ACTUATORS order. healthy: False once the physics went unstable.
    """

    time: float
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    base_pos: np.ndarray
    base_quat: np.ndarray
    base_lin_vel: np.ndarray
    base_ang_vel: np.ndarray
    projected_gravity: np.ndarray
    torso_quat: np.ndarray
    tactile_left: np.ndarray
    tactile_right: np.ndarray
    hand_force_left: np.ndarray
    hand_force_right: np.ndarray
    healthy: bool

    @property
    def fallen(self) -> bool:
        """DESIGN §4b: pelvis below 0.18 m or projected gravity z above -0.25."""
        z, gz = self.base_pos[2], self.projected_gravity[2]
        return bool(z < robot.FALLEN_HEIGHT or gz > robot.FALLEN_GRAVITY_Z)


def _base(data: mujoco.MjData, ix: RobotIndex) -> tuple[np.ndarray, ...]:
    if ix.free_qpos >= 0:
        q, v = ix.free_qpos, ix.free_dof
        return (data.qpos[q : q + 3].copy(), data.qpos[q + 3 : q + 7].copy(),
                data.qvel[v : v + 3].copy(), data.qvel[v + 3 : v + 6].copy())  # fmt: skip
    b = ix.pelvis_body
    return data.xpos[b].copy(), data.xquat[b].copy(), np.zeros(3), np.zeros(3)


def read_state(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    ix: RobotIndex,
    tcfg: tactile.TactileConfig,
    healthy: bool,
) -> SimState:
    """Copy the published state out of `data`."""
    pos, quat, lin, ang = _base(data, ix)
    rot = data.xmat[ix.pelvis_body].reshape(3, 3)
    grav = rot.T @ np.array([0.0, 0.0, -1.0])
    touch = []
    for hand in ix.hands:
        if hand.tactile_adr.size:
            touch.append(tactile.counts(data.sensordata, hand.tactile_adr, tcfg))
        else:
            touch.append(np.zeros(robot.N_TAXELS, np.uint16))
    jq, jd = ix.joint_qpos, ix.joint_dof
    return SimState(
        time=float(data.time),
        q=data.qpos[jq],
        dq=data.qvel[jd],
        tau=data.qfrc_actuator[jd],
        base_pos=pos,
        base_quat=quat,
        base_lin_vel=lin,
        base_ang_vel=ang,
        projected_gravity=grav,
        torso_quat=data.xquat[ix.torso_body].copy(),
        tactile_left=touch[0],
        tactile_right=touch[1],
        hand_force_left=data.sensordata[ix.hands[0].force_adr],
        hand_force_right=data.sensordata[ix.hands[1].force_adr],
        healthy=healthy,
    )
