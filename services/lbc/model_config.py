"""`ModelBackendConfig`, the model backend's gains (services/lbc/model_based.py), on its own so
that the service's config (`LBCConfig.model`) does not import mink and MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ModelBackendConfig:
    """Gains of the model backend. Costs are mink task weights; rates in [unit/s]."""

    dt: float = 0.02  # control period [s]
    foot_cost: float = 50.0
    torso_cost: float = 5.0
    height_cost: float = 20.0
    com_cost: float = 50.0
    heading_cost: float = 10.0
    pelvis_upright_cost: float = 0.5
    posture_cost: float = 0.02
    waist_posture_cost: float = 0.02
    max_joint_vel: float = 3.0  # IK joint speed limit [rad/s]
    height_rate: float = 0.4  # command rate limits [m/s], [rad/s]
    angle_rate: float = 1.5  # roll, pitch
    yaw_rate: float = 3.0
    # acceleration limits of the command filter [m/s^2], [rad/s^2]; 0: rate limit only.
    # Yaw: a 3 rad/s trapezoid (E_yaw -20 %; with the anchors following the feet it costs
    # no falls, without them it did: docs/lbc.md)
    height_acc: float = 0.0
    angle_acc: float = 0.0
    yaw_acc: float = 15.0
    dcm_gain: float = 1.5  # k in p = c_ref + (1 + k)(xi - c_ref)
    cop_margin: float = 0.015  # support polygon shrink [m]
    com_offset_x: float = 0.0  # COM target ahead of the sole midpoint [m]
    ki_angle: float = 2.0  # integrator gains [1/s]
    ki_height: float = 2.0
    i_angle_max: float = 0.15  # [rad]
    i_height_max: float = 0.05  # [m]
    feedforward: bool = True
    # the feed-forward's gravity torques and foot-force Jacobians on the measured
    # configuration (else on the reference's): when the legs sag away from the reference
    # under load, the torques are those of the posture the robot is in (12 seeds of long
    # episodes: 87 falls against 107, every error 2-9 % lower; docs/lbc.md)
    ff_measured: bool = True
    # the sim's PD damps the reference's own motion (-kd dq): lead the target by
    # kd / kp * dq_ref (the reference's joint velocity over the last tick); cuts the waist's
    # lag behind a torso move by 35-60 %
    lead_velocity: bool = True
    # the IK keeps the pelvis tilt from upright below this [rad] (65 deg; a linearised
    # inequality; 0: no limit): the sim, like the robot's safety layer, calls a pelvis
    # tilted past ~75.5 deg (projected gravity z > -0.25) a fall, however well balanced
    # (12 seeds of long episodes: 68 falls against 87; docs/lbc.md)
    max_pelvis_tilt: float = 1.13
    pelvis_frame: bool = True  # torso command relative to the pelvis heading (else the feet's)
    # foot anchors follow the measured feet (a flat foot on the floor) with this time
    # constant [s], so that a foot that slipped is not pulled back; 0: anchored at reset
    reanchor_s: float = 2.0
    reanchor_tilt: float = 0.05  # a foot tilted more than this [rad] is not followed
    reanchor_z: float = 0.01  # nor one whose sole is higher than this [m]
    # command governor: between heights govern_h [m], |roll| <= govern_roll and
    # pitch >= govern_pitch [rad] grow linearly from the first value to the second
    govern_h: tuple[float, float] = (0.35, 0.6)
    govern_roll: tuple[float, float] = (0.3, 0.7)
    govern_pitch: tuple[float, float] = (0.15, -0.52)

    def __post_init__(self) -> None:
        if self.dt <= 0 or self.max_joint_vel <= 0:
            raise ValueError("ModelBackendConfig: dt and max_joint_vel must be > 0")
        for key in ("height_rate", "angle_rate", "yaw_rate"):
            if not getattr(self, key) > 0:
                raise ValueError(f"ModelBackendConfig.{key}: {getattr(self, key)}; must be > 0")
        for key in ("height_acc", "angle_acc", "yaw_acc"):
            if not getattr(self, key) >= 0:
                raise ValueError(f"ModelBackendConfig.{key}: {getattr(self, key)}; must be >= 0 "
                                 "(0: no acceleration limit)")  # fmt: skip
        if not 0 <= self.max_pelvis_tilt < 1.5708:
            raise ValueError(f"ModelBackendConfig.max_pelvis_tilt: {self.max_pelvis_tilt}; must "
                             "be in [0, pi/2) rad (0: no limit)")  # fmt: skip
        if not (self.reanchor_tilt > 0 and self.reanchor_z > 0):
            raise ValueError(f"ModelBackendConfig.reanchor_tilt, reanchor_z: {self.reanchor_tilt}, "
                             f"{self.reanchor_z}; must be > 0")  # fmt: skip
        if not self.reanchor_s >= 0:
            raise ValueError(f"ModelBackendConfig.reanchor_s: {self.reanchor_s}; must be >= 0 "
                             "(0: the feet stay anchored where they were at reset)")  # fmt: skip
