"""Robot constants: joint names, index groups and the tactile layout (DESIGN §4, §4b).

Every service takes its joint order from here; nothing else hard-codes an index.
"""

from __future__ import annotations

from typing import Final, NamedTuple

ROBOT: Final = "g1"

_LEG: Final = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_WAIST: Final = ("waist_yaw", "waist_roll", "waist_pitch")
_ARM: Final = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_roll",
    "wrist_pitch",
    "wrist_yaw",
)

#: The 29 body joints in the authors' order: left leg, right leg, waist, left arm, right arm.
BODY_JOINTS: Final[tuple[str, ...]] = (
    *(f"left_{j}_joint" for j in _LEG),
    *(f"right_{j}_joint" for j in _LEG),
    *(f"{j}_joint" for j in _WAIST),
    *(f"left_{j}_joint" for j in _ARM),
    *(f"right_{j}_joint" for j in _ARM),
)
N_BODY: Final = len(BODY_JOINTS)  # 29

#: Index groups into BODY_JOINTS.
LOWER: Final = slice(0, 15)  # legs + waist, owned by the LBC
UPPER: Final = slice(15, 29)  # 14 arm joints, owned by IK
N_LOWER: Final = 15
N_UPPER: Final = 14

SIDES: Final = ("left", "right")

#: Hand actuators in the hand's own order (DESIGN §4).
HAND_ACTUATORS: Final = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")
N_HAND_ACT: Final = 6

#: The 12 joints of one hand; *_2 of a finger and thumb_3/thumb_4 are coupled.
HAND_JOINTS_ONE: Final = (
    "little_1",
    "little_2",
    "ring_1",
    "ring_2",
    "middle_1",
    "middle_2",
    "index_1",
    "index_2",
    "thumb_1",  # rotation
    "thumb_2",  # bend
    "thumb_3",
    "thumb_4",
)
N_HAND_JOINTS: Final = 12
HAND_JOINTS: Final[tuple[str, ...]] = tuple(
    f"{s}_hand_{j}_joint" for s in SIDES for j in HAND_JOINTS_ONE
)
N_HAND_JOINTS_BOTH: Final = 24

#: Joint state carries the body and both hands: 29 + 24 joints.
N_JOINTS: Final = N_BODY + N_HAND_JOINTS_BOTH  # 53


class Patch(NamedTuple):
    """One tactile pad: its region, name, grid and flat range within the hand's 1062."""

    region: str
    name: str
    rows: int
    cols: int
    start: int

    @property
    def size(self) -> int:
        return self.rows * self.cols

    @property
    def stop(self) -> int:
        return self.start + self.size


def _layout() -> tuple[Patch, ...]:
    spec: list[tuple[str, str, int, int]] = []
    for finger in ("pinky", "ring", "middle", "index"):
        spec += [(finger, "tip", 3, 3), (finger, "nail", 12, 8), (finger, "pad", 10, 8)]
    spec += [
        ("thumb", "tip", 3, 3),
        ("thumb", "nail", 12, 8),
        ("thumb", "middle", 3, 3),
        ("thumb", "pad", 12, 8),
    ]
    spec += [("palm", "palm", 8, 14)]
    out: list[Patch] = []
    start = 0
    for region, name, rows, cols in spec:
        out.append(Patch(region, name, rows, cols, start))
        start += rows * cols
    return tuple(out)


#: The 17 patches of one hand in flat (register) order. Every grid is row-major.
TACTILE_PATCHES: Final = _layout()
TACTILE_REGIONS: Final = ("pinky", "ring", "middle", "index", "thumb", "palm")
N_TAXELS: Final = TACTILE_PATCHES[-1].stop  # 1062
TACTILE_MAX: Final = 4095  # raw count ceiling, as on the real hand


def patch(region: str, name: str) -> Patch:
    """The patch named `name` of `region`, e.g. patch("index", "tip")."""
    for p in TACTILE_PATCHES:
        if p.region == region and p.name == name:
            return p
    valid = ", ".join(f"{p.region}/{p.name}" for p in TACTILE_PATCHES)
    raise KeyError(f"no tactile patch {region}/{name}; valid: {valid}")


def region_range(region: str) -> tuple[int, int]:
    """Flat [start, stop) of one region (finger or palm)."""
    ps = [p for p in TACTILE_PATCHES if p.region == region]
    if not ps:
        raise KeyError(f"no tactile region {region!r}; valid: {', '.join(TACTILE_REGIONS)}")
    return ps[0].start, ps[-1].stop


assert N_BODY == 29 and N_TAXELS == 1062


# --- Body actuation (DESIGN §4b) ------------------------------------------------------------
#
# PD gains: the values commonly used for the G1 29-DoF in Unitree's MuJoCo sim2sim deploy
# configs (unitree_rl_gym `deploy_mujoco/configs/g1.yaml` for the legs: hip 100/2, knee 150/4,
# ankle 40/2) and the 29-DoF whole-body sim2sim configs derived from it (waist 200/5, arms and
# wrists 40/1). Effort limits: `actuatorfrcrange` of the Menagerie G1 29-DoF (`g1.xml`, BSD-3);
# tests/test_sim_model.py checks them against the packaged model.

_LEG_DEFAULT: Final = (-0.1, 0.0, 0.0, 0.3, -0.2, 0.0)  # unitree_rl_gym g1 default angles
_LEG_KP: Final = (100.0, 100.0, 100.0, 150.0, 40.0, 40.0)
_LEG_KD: Final = (2.0, 2.0, 2.0, 4.0, 2.0, 2.0)
_LEG_EFFORT: Final = (88.0, 139.0, 88.0, 139.0, 50.0, 50.0)
_WAIST_EFFORT: Final = (88.0, 50.0, 50.0)
_ARM_EFFORT: Final = (25.0, 25.0, 25.0, 25.0, 25.0, 5.0, 5.0)


def _arm_default(side: str) -> tuple[float, ...]:
    roll = 0.2 if side == "left" else -0.2  # Menagerie "stand" keyframe
    return (0.2, roll, 0.0, 1.28, 0.0, 0.0, 0.0)


#: Default (standing) pose of the 29 body joints in BODY_JOINTS order, [rad].
DEFAULT_POSE: Final[tuple[float, ...]] = (
    *_LEG_DEFAULT,
    *_LEG_DEFAULT,
    0.0,
    0.0,
    0.0,
    *_arm_default("left"),
    *_arm_default("right"),
)
#: PD stiffness per body joint, [N m / rad].
BODY_KP: Final[tuple[float, ...]] = (*_LEG_KP, *_LEG_KP, 200.0, 200.0, 200.0, *(40.0,) * 14)
#: PD damping per body joint, [N m s / rad].
BODY_KD: Final[tuple[float, ...]] = (*_LEG_KD, *_LEG_KD, 5.0, 5.0, 5.0, *(1.0,) * 14)
#: Effort (torque) limit per body joint, [N m].
BODY_EFFORT_LIMIT: Final[tuple[float, ...]] = (
    *_LEG_EFFORT,
    *_LEG_EFFORT,
    *_WAIST_EFFORT,
    *_ARM_EFFORT,
    *_ARM_EFFORT,
)
#: Pelvis height below which the robot counts as fallen, [m] (DESIGN §4b).
FALLEN_HEIGHT: Final = 0.18
#: Projected-gravity z above which the robot counts as fallen (DESIGN §4b).
FALLEN_GRAVITY_Z: Final = -0.25


# --- Hand actuation and coupling (DESIGN §4) ------------------------------------------------

#: The joint each hand actuator drives, in HAND_ACTUATORS order.
HAND_ACT_JOINTS: Final = ("little_1", "ring_1", "middle_1", "index_1", "thumb_2", "thumb_1")
FINGER_RANGE: Final = (0.0, 1.4381)  # finger_1, [rad]
THUMB_ROTATION_RANGE: Final = (0.0, 1.1641)  # thumb_1, [rad]
THUMB_BEND_RANGE: Final = (0.0, 0.5864)  # thumb_2, [rad]
#: Target range per hand actuator, [rad], in HAND_ACTUATORS order.
HAND_ACT_RANGE: Final[tuple[tuple[float, float], ...]] = (
    *(FINGER_RANGE,) * 4,
    THUMB_BEND_RANGE,
    THUMB_ROTATION_RANGE,
)
#: Coupled joints: (follower, leader, ratio) with q_follower = ratio * q_leader.
HAND_COUPLINGS: Final[tuple[tuple[str, str, float], ...]] = (
    *((f"{f}_2", f"{f}_1", 1.0843) for f in ("little", "ring", "middle", "index")),
    ("thumb_3", "thumb_2", 0.8024),
    ("thumb_4", "thumb_3", 0.9487),
)

assert len(DEFAULT_POSE) == len(BODY_KP) == len(BODY_KD) == len(BODY_EFFORT_LIMIT) == N_BODY
