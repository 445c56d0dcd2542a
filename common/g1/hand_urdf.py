"""URDF of the generated hand, from the same `hand_links` as the MJCF (for retargeting / IK).

Link frames are the MJCF body frames, joints have the same names, axes and limits; coupled
joints carry `<mimic>` with the coupling ratio; each fingertip point is a fixed child link
named like the MJCF tip site (`{side}_hand_{finger}_tip`). The root link is the palm (H).
"""

from __future__ import annotations

import math
from xml.etree import ElementTree as ET

from common import robot

from .hand import HandParams, Quat, hand_links, hand_tips, joint_name


def _fmt(values: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def quat_to_rpy(q: Quat) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _box_inertia(mass: float, half: tuple[float, float, float]) -> tuple[float, float, float]:
    a, b, c = (2 * h for h in half)
    return (mass * (b * b + c * c) / 12, mass * (a * a + c * c) / 12, mass * (a * a + b * b) / 12)


def _link(root: ET.Element, name: str, mass: float, box_pos: tuple, half: tuple) -> None:
    link = ET.SubElement(root, "link", name=name)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "origin", xyz=_fmt(box_pos), rpy="0 0 0")
    ET.SubElement(inertial, "mass", value=f"{mass:.9g}")
    ixx, iyy, izz = _box_inertia(mass, half)
    ET.SubElement(inertial, "inertia", ixx=f"{ixx:.9g}", ixy="0", ixz="0", iyy=f"{iyy:.9g}",
                  iyz="0", izz=f"{izz:.9g}")  # fmt: skip
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=_fmt(box_pos), rpy="0 0 0")
        geom = ET.SubElement(el, "geometry")
        ET.SubElement(geom, "box", size=_fmt([2 * h for h in half]))


def _mimics(side: str) -> dict[str, tuple[str, float]]:
    return {
        joint_name(side, f): (joint_name(side, leader), ratio)
        for f, leader, ratio in robot.HAND_COUPLINGS
    }


def hand_urdf(side: str, params: HandParams | None = None) -> str:
    """The URDF (a string) of one hand, rooted at its palm link."""
    params = params or HandParams()
    root = ET.Element("robot", name=f"{side}_inspire_hand")
    mimics = _mimics(side)
    for link in hand_links(params, side):
        _link(root, link.name, link.mass, link.box_pos, link.box_half)
        if not link.parent:
            continue
        joint = ET.SubElement(root, "joint", name=link.joint, type="revolute")
        ET.SubElement(joint, "origin", xyz=_fmt(link.pos), rpy=_fmt(quat_to_rpy(link.quat)))
        ET.SubElement(joint, "parent", link=link.parent)
        ET.SubElement(joint, "child", link=link.name)
        ET.SubElement(joint, "axis", xyz=_fmt(link.axis))
        limit = params.thumb_force if "thumb" in link.joint else params.finger_force
        ET.SubElement(joint, "limit", lower=f"{link.range[0]:.9g}", upper=f"{link.range[1]:.9g}",
                      effort=f"{limit:.9g}", velocity="6.0")  # fmt: skip
        if link.joint in mimics:
            leader, ratio = mimics[link.joint]
            ET.SubElement(joint, "mimic", joint=leader, multiplier=f"{ratio:.9g}", offset="0")
    for tip in hand_tips(params, side):
        ET.SubElement(root, "link", name=tip.name)
        joint = ET.SubElement(root, "joint", name=f"{tip.name}_joint", type="fixed")
        ET.SubElement(joint, "origin", xyz=_fmt(tip.pos), rpy="0 0 0")
        ET.SubElement(joint, "parent", link=tip.link)
        ET.SubElement(joint, "child", link=tip.name)
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
