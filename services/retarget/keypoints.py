"""Synthetic human hand keypoints (MediaPipe order, wrist frame, [m]) for tests and the bench.

A simple kinematic human hand of average adult size: four planar fingers (MCP, PIP, DIP
flexion, a little splay) and a thumb chain, posed by joint angles. Frame = the robot hand's
wrist frame H of the same side (docs/ik_retarget.md): origin at the wrist, x towards the
middle-finger knuckle, z out of the palm, y towards the thumb for the left hand (the right
hand is the mirror image, y towards the little finger).

MediaPipe order: 0 wrist; thumb 1 CMC, 2 MCP, 3 IP, 4 tip; index 5-8; middle 9-12;
ring 13-16; little 17-20 (knuckle, PIP, DIP, tip).
"""

from __future__ import annotations

from typing import Final, NamedTuple

import numpy as np

from common import robot

#: Knuckle (MCP) position in the left-hand frame and (proximal, middle, distal) lengths [m].
_FINGERS: Final = {
    "index": ((0.086, 0.024, 0.0), (0.040, 0.024, 0.019)),
    "middle": ((0.089, 0.005, 0.0), (0.045, 0.027, 0.020)),
    "ring": ((0.084, -0.013, 0.0), (0.041, 0.026, 0.019)),
    "little": ((0.076, -0.029, 0.0), (0.033, 0.019, 0.018)),
}
_SPLAY: Final = {"index": 0.08, "middle": 0.0, "ring": -0.06, "little": -0.14}  # [rad] about z
_THUMB_CMC: Final = (0.025, 0.022, -0.006)
_THUMB_LEN: Final = (0.044, 0.032, 0.027)  # metacarpal, proximal, distal [m]
FINGER_ORDER: Final = ("index", "middle", "ring", "little")  # MediaPipe order after the thumb
TIP_INDEX: Final = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "little": 20}


class HandPose(NamedTuple):
    """Per finger (MCP, PIP, DIP) flexion [rad]; the thumb by its tip position (left-hand
    frame, [m]) and how much its chain arches (0 straight, 1 curled)."""

    fingers: dict[str, tuple[float, float, float]]
    thumb_tip: tuple[float, float, float]
    thumb_arch: float = 0.0


_OPEN_FINGER: Final = (0.05, 0.05, 0.02)
_CURL: Final = (1.45, 1.6, 0.9)
_THUMB_OPEN: Final = (0.098, 0.090, 0.020)  # thumb out, slightly in front of the palm
_THUMB_FIST: Final = (0.075, 0.012, 0.055)  # over the curled index and middle
_THUMB_ACROSS: Final = (0.070, -0.005, 0.025)  # curled alone, onto the palm


def _pose(curled: tuple[str, ...]) -> HandPose:
    fingers = {f: (_CURL if f in curled else _OPEN_FINGER) for f in FINGER_ORDER}
    if "thumb" not in curled:
        return HandPose(fingers, _THUMB_OPEN)
    return HandPose(fingers, _THUMB_FIST if len(curled) > 1 else _THUMB_ACROSS, 1.0)


def _finger_points(name: str, flex: tuple[float, float, float]) -> np.ndarray:
    base, lengths = _FINGERS[name]
    splay = _SPLAY[name]
    pts = [np.array(base, np.float64)]
    angle = 0.0
    for length, bend in zip(lengths, flex, strict=True):
        angle += bend
        d = np.array([np.cos(angle) * np.cos(splay), np.cos(angle) * np.sin(splay), np.sin(angle)])
        pts.append(pts[-1] + length * d)
    return np.array(pts)  # (4, 3): knuckle, PIP, DIP, tip


def _thumb_points(tip: np.ndarray, arch: float) -> np.ndarray:
    """CMC, MCP, IP, tip: along the CMC-tip line at the bone-length fractions, the middle
    joints pushed out (dorsally and sideways) by up to 2 cm as the thumb curls."""
    cmc = np.array(_THUMB_CMC, np.float64)
    frac = np.cumsum(_THUMB_LEN)[:2] / np.sum(_THUMB_LEN)
    out = np.array([0.0, 0.5, -1.0]) / np.sqrt(1.25)
    mid = [cmc + f * (tip - cmc) + arch * 0.02 * np.sin(np.pi * f) * out for f in frac]
    return np.array([cmc, *mid, tip])


def keypoints(pose: HandPose, side: str = "left") -> np.ndarray:
    """(21, 3) keypoints of `pose` in the wrist frame of `side`, [m]."""
    if side not in robot.SIDES:
        raise ValueError(f"unknown side {side!r}; valid: {', '.join(robot.SIDES)}")
    parts = [np.zeros((1, 3)), _thumb_points(np.array(pose.thumb_tip, np.float64), pose.thumb_arch)]
    parts += [_finger_points(f, pose.fingers[f]) for f in FINGER_ORDER]
    out = np.concatenate(parts)
    if side == "right":
        out[:, 1] *= -1.0
    return out


def pinch_keypoints(side: str = "left") -> np.ndarray:
    """Thumb tip touching the index tip; the index half flexed, the other fingers open."""
    fingers = {**_pose(()).fingers, "index": (0.75, 0.75, 0.35)}
    index_tip = _finger_points("index", fingers["index"])[-1]
    return keypoints(HandPose(fingers, tuple(index_tip), 0.5), side)


def named_poses(side: str = "left") -> dict[str, np.ndarray]:
    """The benchmark's target shapes: open, fist, pinch and each finger curled alone."""
    out = {
        "open": keypoints(_pose(()), side),
        "fist": keypoints(_pose(("thumb", *FINGER_ORDER)), side),
    }
    out["pinch"] = pinch_keypoints(side)
    for f in ("thumb", *FINGER_ORDER):
        out[f"{f}_alone"] = keypoints(_pose((f,)), side)
    return out


def sequence(target: np.ndarray, start: np.ndarray, frames: int, hold: int) -> np.ndarray:
    """(frames + hold, 21, 3): a smooth move from `start` to `target`, then held."""
    s = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, frames))
    move = start[None] + s[:, None, None] * (target - start)[None]
    return np.concatenate([move, np.repeat(target[None], hold, axis=0)])
