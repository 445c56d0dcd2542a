"""The Inspire RH56DFTP-style hand, generated from the project's own parameters.

The hand is described once, as a list of `Link`s (a kinematic tree of boxes), by
`hand_links(params, side)`; the MJCF builder (`common.g1.hand_mjcf.add_hand`) and the URDF
emitter (`common.g1.hand_urdf.hand_urdf`) both read that list, so the two agree by
construction.

Hand frame H (the frame of `{side}_hand_palm_link`): x along the fingers (distal), z out of the
palm (the grasping side), y towards the index/thumb side for the left hand. The right hand
is the mirror image through the H x-z plane. Everything below is written for the left hand
and mirrored by `mirror_vec` / `_mirror_axis` / `_mirror_quat`. Lengths in [m], angles in
[rad], masses in [kg].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from common import robot

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z
FINGERS = ("little", "ring", "middle", "index")
THUMB_LINKS = ("thumb_1", "thumb_2", "thumb_3", "thumb_4")


@dataclass(frozen=True)
class FingerParams:
    """One finger: where its first joint sits in H (left hand) and its two links.

    proximal / distal: (length, width, thickness) of the link boxes, [m].
    """

    base: Vec3
    proximal: Vec3
    distal: Vec3


def _default_fingers() -> tuple[FingerParams, ...]:
    return (
        FingerParams((0.082, -0.027, 0.0), (0.040, 0.015, 0.013), (0.030, 0.014, 0.012)),
        FingerParams((0.086, -0.009, 0.0), (0.044, 0.016, 0.014), (0.034, 0.015, 0.012)),
        FingerParams((0.088, 0.009, 0.0), (0.047, 0.016, 0.014), (0.036, 0.015, 0.012)),
        FingerParams((0.086, 0.027, 0.0), (0.044, 0.016, 0.014), (0.034, 0.015, 0.012)),
    )


@dataclass(frozen=True)
class HandParams:
    """Geometry, inertia and actuation of one hand (left-hand coordinates, SI units)."""

    palm: Vec3 = (0.085, 0.078, 0.028)  # length (x), width (y), thickness (z)
    palm_mass: float = 0.30
    fingers: tuple[FingerParams, ...] = field(default_factory=_default_fingers)
    thumb_base: Vec3 = (0.024, 0.030, 0.008)  # thumb_1 joint in H
    thumb_yaw: float = 1.0  # angle of the thumb chain from +x towards +y in the palm plane
    #: (length, width, thickness) of thumb_1 (lateral base), thumb_2, thumb_3, thumb_4 links.
    thumb: tuple[Vec3, ...] = (
        (0.016, 0.018, 0.016),
        (0.040, 0.018, 0.016),
        (0.022, 0.017, 0.015),
        (0.030, 0.016, 0.014),
    )
    link_density: float = 1000.0  # [kg/m^3] of finger and thumb boxes
    mount_pos: Vec3 = (0.0415, 0.003, 0.0)  # H origin in wrist_yaw_link (left), as the rubber hand
    armature: float = 0.002  # [kg m^2]
    damping: float = 0.02  # [N m s/rad]
    frictionloss: float = 0.0  # [N m]; set explicitly: the G1's childclass would give 0.3
    kp: float = 4.0  # position actuator stiffness, [N m/rad]
    kv: float = 0.15  # position actuator damping, [N m s/rad]
    finger_force: float = 1.2  # actuator force limit of the fingers, [N m]
    thumb_force: float = 1.5  # actuator force limit of thumb bend and rotation, [N m]
    couple_solref: tuple[float, float] = (0.01, 1.0)  # stiffness of the coupling constraints

    def __post_init__(self) -> None:
        if len(self.fingers) != 4 or len(self.thumb) != 4:
            raise ValueError("HandParams needs 4 fingers (little..index) and 4 thumb links")
        dims = [*self.palm, *(d for t in self.thumb for d in t)]
        dims += [d for f in self.fingers for d in (*f.proximal, *f.distal)]
        if min(dims) <= 0:
            raise ValueError("HandParams: every link dimension must be > 0 m")
        for name in ("palm_mass", "link_density", "kp", "finger_force", "thumb_force"):
            if getattr(self, name) <= 0:
                raise ValueError(f"HandParams.{name} must be > 0, got {getattr(self, name)}")
        if min(self.armature, self.damping, self.kv, self.frictionloss) < 0:
            raise ValueError("HandParams: armature, damping, frictionloss and kv must be >= 0")


class Link(NamedTuple):
    """One rigid link: body frame in its parent's frame, its joint, its collision box."""

    name: str  # full body / URDF link name
    parent: str  # parent link name ("" for the hand base)
    pos: Vec3
    quat: Quat
    joint: str  # full joint name, "" for a fixed link
    axis: Vec3
    range: tuple[float, float]
    box_pos: Vec3  # box centre in the link frame
    box_half: Vec3  # box half sizes
    mass: float


class Tip(NamedTuple):
    """A fingertip point (centre of the tip pad) on a link."""

    name: str
    link: str
    pos: Vec3


def _sign(side: str) -> float:
    if side not in robot.SIDES:
        raise ValueError(f"unknown side {side!r}; valid: {', '.join(robot.SIDES)}")
    return 1.0 if side == "left" else -1.0


def mirror_vec(v: Vec3, s: float) -> Vec3:
    """A position or direction of the left hand, mirrored for the right (s = -1)."""
    return (v[0], s * v[1], v[2])


def _mirror_axis(a: Vec3, s: float) -> Vec3:
    # A rotation axis is a pseudo-vector: under the reflection y -> -y it maps to -M a.
    return a if s > 0 else (-a[0], a[1], -a[2])


def _mirror_quat(q: Quat, s: float) -> Quat:
    return q if s > 0 else (q[0], -q[1], q[2], -q[3])


def _rotz(angle: float) -> Quat:
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def body_name(side: str, link: str) -> str:
    return f"{side}_hand_{link}_link"


def joint_name(side: str, joint: str) -> str:
    return f"{side}_hand_{joint}_joint"


def _joint_range(joint: str) -> tuple[float, float]:
    """Range of any hand joint: the primary range, times the coupling ratios for followers."""
    primary = dict(zip(robot.HAND_ACT_JOINTS, robot.HAND_ACT_RANGE, strict=True))
    if joint in primary:
        return primary[joint]
    for follower, leader, ratio in robot.HAND_COUPLINGS:
        if follower == joint:
            lo, hi = _joint_range(leader)
            return (ratio * lo, ratio * hi)
    raise KeyError(joint)


def _box_link(
    name: str,
    parent: str,
    pos: Vec3,
    joint: str,
    axis: Vec3,
    dims: Vec3,
    density: float,
    quat: Quat = (1.0, 0.0, 0.0, 0.0),
) -> Link:
    """A link whose box runs from the joint along +x: dims = (length, width, thickness)."""
    length, width, thick = dims
    short = joint.removesuffix("_joint").split("_hand_")[-1]
    return Link(
        name,
        parent,
        pos,
        quat,
        joint,
        axis,
        _joint_range(short),
        (length / 2, 0.0, 0.0),
        (length / 2, width / 2, thick / 2),
        density * length * width * thick,
    )


def _finger_links(p: HandParams, side: str, s: float) -> list[Link]:
    palm = body_name(side, "palm")
    flex = _mirror_axis((0.0, -1.0, 0.0), s)  # positive angle curls towards +z (palm side)
    out: list[Link] = []
    for finger, fp in zip(FINGERS, p.fingers, strict=True):
        l1, l2 = body_name(side, f"{finger}_1"), body_name(side, f"{finger}_2")
        out.append(
            _box_link(
                l1,
                palm,
                mirror_vec(fp.base, s),
                joint_name(side, f"{finger}_1"),
                flex,
                fp.proximal,
                p.link_density,
            )
        )
        out.append(
            _box_link(
                l2,
                l1,
                (fp.proximal[0], 0.0, 0.0),
                joint_name(side, f"{finger}_2"),
                flex,
                fp.distal,
                p.link_density,
            )
        )
    return out


def _thumb_links(p: HandParams, side: str, s: float) -> list[Link]:
    names = [body_name(side, t) for t in THUMB_LINKS]
    (l1, w1, t1), rest = p.thumb[0], p.thumb[1:]
    # thumb_1 (rotation) turns about the palm's long axis; its box runs laterally (+y).
    base = Link(
        names[0],
        body_name(side, "palm"),
        mirror_vec(p.thumb_base, s),
        (1.0, 0.0, 0.0, 0.0),
        joint_name(side, "thumb_1"),
        _mirror_axis((1.0, 0, 0), s),
        _joint_range("thumb_1"),
        mirror_vec((0.0, l1 / 2, 0.0), s),
        (w1 / 2, l1 / 2, t1 / 2),
        p.link_density * l1 * w1 * t1,
    )
    out = [base]
    bend = _mirror_axis((0.0, 0.0, -1.0), s)  # positive angle curls towards the fingers
    pos: Vec3 = mirror_vec((0.0, l1, 0.0), s)
    quat = _mirror_quat(_rotz(p.thumb_yaw), s)
    for k, dims in enumerate(rest, start=1):
        out.append(
            _box_link(
                names[k],
                names[k - 1],
                pos,
                joint_name(side, THUMB_LINKS[k]),
                bend,
                dims,
                p.link_density,
                quat,
            )
        )
        pos, quat = (dims[0], 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
    return out


def hand_links(params: HandParams, side: str) -> tuple[Link, ...]:
    """The hand's links, parents first; the first is the palm, whose frame is H."""
    s = _sign(side)
    length, width, thick = params.palm
    palm = Link(
        body_name(side, "palm"),
        "",
        (0.0, 0.0, 0.0),
        (1.0, 0.0, 0.0, 0.0),
        "",
        (0.0, 0.0, 0.0),
        (0.0, 0.0),
        (length / 2, 0.0, 0.0),
        (length / 2, width / 2, thick / 2),
        params.palm_mass,
    )
    return (palm, *_finger_links(params, side, s), *_thumb_links(params, side, s))


def hand_tips(params: HandParams, side: str) -> tuple[Tip, ...]:
    """Fingertip points (centre of each tip pad), in FINGERS order then the thumb."""
    tips = [
        Tip(f"{side}_hand_{f}_tip", body_name(side, f"{f}_2"), (fp.distal[0], 0.0, 0.0))
        for f, fp in zip(FINGERS, params.fingers, strict=True)
    ]
    tips.append(
        Tip(f"{side}_hand_thumb_tip", body_name(side, "thumb_4"), (params.thumb[3][0], 0.0, 0.0))
    )
    return tuple(tips)


def mount_quat(side: str) -> Quat:
    """Orientation of H in the G1 wrist_yaw_link: palm faces the body midline, thumb up."""
    c = math.sqrt(0.5)
    return (c, _sign(side) * c, 0.0, 0.0)
