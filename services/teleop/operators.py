"""Operator sources behind one interface: scripted (per task), replay, keyboard.

An operator produces *operator-level* motion (VR-frame head, wrists, hand keypoints,
joystick) at the teleop rate; the teleop service maps it to commands exactly as it would
a person's. A live VR source plugs in by implementing `Operator` (e.g. a WebXR bridge that
fills `OperatorSample`s from a browser's poses, converting with `y_up_to_z_up`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from services.retarget.keypoints import named_poses

from .mapping import (
    Calibration,
    MappingConfig,
    OperatorSample,
    Pose,
    calibrate,
    head_for_torso,
    wrist_to_operator,
)


@dataclass
class Context:
    """What an operator may look at: the newest messages by key suffix, and sim time."""

    latest: dict[str, Any]
    t: float  # [s] since the episode started


class Operator(Protocol):
    def reset(self, seed: int) -> None: ...
    def sample(self, ctx: Context) -> OperatorSample | None:
        """The operator's motion now, or None when it has nothing (the commands go stale)."""
        ...

    def done(self) -> bool: ...


#: The calibration every synthetic operator uses: head at 1.6 m, facing +x of V.
SYNTHETIC_HEAD = Pose(np.array([0.0, 0.0, 1.6]), np.array([1.0, 0.0, 0.0, 0.0]))


def _hand_quat(fingers_dir: np.ndarray, palm_normal: np.ndarray) -> np.ndarray:
    """Quaternion (w x y z) of the hand frame H with x along the fingers and z out of the
    palm (docs/ik_retarget.md)."""
    x = fingers_dir / np.linalg.norm(fingers_dir)
    z = palm_normal - x * (palm_normal @ x)
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    return Rotation.from_matrix(np.column_stack([x, y, z])).as_quat(scalar_first=True)


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s)


def world_to_robot(p_w: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray) -> np.ndarray:
    r = Rotation.from_quat(base_quat, scalar_first=True)
    return r.inv().apply(np.asarray(p_w) - base_pos)


@dataclass(frozen=True)
class InsertTPlan:
    """Phase durations [s] and geometry of the scripted insert_t operator."""

    home: float = 1.0
    reach: float = 2.0
    descend: float = 1.5
    close: float = 1.2
    lift: float = 1.2
    carry: float = 2.5
    lower: float = 2.0
    release: float = 1.0
    retreat: float = 1.0
    above: float = 0.08  # pre-grasp height above the grasp [m]
    palm_clear: float = 0.006  # palm surface above the block top at the grasp [m]
    palm_half: tuple[float, float] = (0.0425, 0.014)  # palm centre along x, half thickness
    block_height: float = 0.03
    noise: float = 0.004  # operator imprecision [m], per episode
    torso_pitch: float = 0.15  # lean forward while working [rad]


class ScriptedInsertT:
    """Grasps the T block from the top with the hand on its side, carries it over the
    slot using the measured block pose (closed loop on the privileged state), lowers it
    in and lets go. Plans in the robot frame and emits VR-frame motion via the inverse
    mapping."""

    def __init__(self, mapping: MappingConfig, plan: InsertTPlan | None = None) -> None:
        self.cfg = mapping
        self.plan = plan or InsertTPlan()
        self.cal: Calibration = calibrate(SYNTHETIC_HEAD)
        self.kp = {s: named_poses(s) for s in ("left", "right")}
        self.rng = np.random.default_rng(0)
        self._grip: tuple[int, np.ndarray, np.ndarray] | None = None
        self._end = sum(
            getattr(self.plan, k)
            for k in (
                "home",
                "reach",
                "descend",
                "close",
                "lift",
                "carry",
                "lower",
                "release",
                "retreat",
            )
        )
        self._t = 0.0

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.offset = self.rng.normal(0.0, self.plan.noise, 3)
        self._grip = None
        self._t = 0.0

    def done(self) -> bool:
        return self._t >= self._end

    def _home(self, side: int) -> tuple[np.ndarray, np.ndarray]:
        y = 0.22 if side == 0 else -0.22
        return np.array([0.25, y, 0.05]), _hand_quat(
            np.array([1.0, 0, 0]), np.array([0, -np.sign(y), 0.0])
        )

    def sample(self, ctx: Context) -> OperatorSample | None:
        task, base = ctx.latest.get("sim/task"), ctx.latest.get("state/base")
        if task is None or base is None:
            return None
        self._t = ctx.t
        names = bytes(task.names.item()).decode().split(",")
        poses = {n: np.asarray(task.poses[i]) for i, n in enumerate(names)}
        bpos, bquat = np.asarray(base.pos), np.asarray(base.quat)
        block_r = world_to_robot(poses["block"][:3], bpos, bquat)
        slot_r = world_to_robot(poses["slot"][:3], bpos, bquat)
        yaw_b = Rotation.from_quat(poses["block"][3:], scalar_first=True).as_euler("ZYX")[0]
        yaw_s = Rotation.from_quat(poses["slot"][3:], scalar_first=True).as_euler("ZYX")[0]
        side = 0 if block_r[1] >= 0 else 1
        pos, quat, closed = self._active_target(ctx.t, side, block_r, slot_r, yaw_b, yaw_s)
        return self._emit(side, pos, quat, closed)

    def _grasp_pose(self, block_r: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.plan
        across = np.array([-np.sin(yaw), np.cos(yaw), 0.0])  # perpendicular to the bar
        if across[1] > 0:  # fingers point away from the body midline of the active side
            across = -across
        fingers = across
        quat = _hand_quat(fingers, np.array([0.0, 0.0, -1.0]))
        top = block_r + np.array([0.0, 0.0, p.block_height / 2])
        origin = top + np.array([0, 0, p.palm_clear + p.palm_half[1]]) - fingers * p.palm_half[0]
        return origin + self.offset, quat

    def _active_target(
        self,
        t: float,
        side: int,
        block_r: np.ndarray,
        slot_r: np.ndarray,
        yaw_b: float,
        yaw_s: float,
    ) -> tuple[np.ndarray, np.ndarray, float]:
        p = self.plan
        home_p, home_q = self._home(side)
        grasp_p, grasp_q = self._grasp_pose(block_r, yaw_b)
        up = np.array([0.0, 0.0, p.above])
        marks = np.cumsum(
            [p.home, p.reach, p.descend, p.close, p.lift, p.carry, p.lower, p.release, p.retreat]
        )
        if t < marks[0]:
            return home_p, home_q, 0.0
        if t < marks[1]:
            s = _min_jerk((t - marks[0]) / p.reach)
            return home_p + s * (grasp_p + up - home_p), grasp_q, 0.0
        if t < marks[2]:
            s = _min_jerk((t - marks[1]) / p.descend)
            return grasp_p + (1 - s) * up, grasp_q, 0.0
        if self._grip is None or t < marks[3]:
            # remember the block in the hand while closing (hand target vs measured block)
            self._grip = (side, grasp_p - block_r, grasp_q)
            return grasp_p, grasp_q, _min_jerk((t - marks[2]) / p.close)
        _, rel, q0 = self._grip
        held = block_r + rel  # where the hand is, from where the block is
        turn = Rotation.from_euler("z", yaw_s - yaw_b)
        over_slot = slot_r + turn.apply(rel) + up
        q_slot = (turn * Rotation.from_quat(q0, scalar_first=True)).as_quat(scalar_first=True)
        if t < marks[4]:
            s = _min_jerk((t - marks[3]) / p.lift)
            return held + s * up, q0, 1.0
        if t < marks[5]:
            s = _min_jerk((t - marks[4]) / p.carry)
            return held + up * (1 - s) + s * (over_slot - held), q_slot if s > 0.5 else q0, 1.0
        if t < marks[6]:
            s = _min_jerk((t - marks[5]) / p.lower)
            return over_slot - s * up, q_slot, 1.0
        if t < marks[7]:
            return over_slot - up, q_slot, 1.0 - _min_jerk((t - marks[6]) / p.release)
        s = _min_jerk((t - marks[7]) / p.retreat)
        return over_slot - up + s * up, q_slot, 0.0

    def _emit(self, side: int, pos: np.ndarray, quat: np.ndarray, closed: float) -> OperatorSample:
        wrists = []
        kps = []
        for s, name in enumerate(("left", "right")):
            if s == side:
                p, q, c = pos, quat, closed
            else:
                p, q = self._home(s)
                c = 0.0
            wrists.append(wrist_to_operator(p, q, s, self.cal, self.cfg))
            kp = self.kp[name]
            kps.append(kp["open"] + c * (kp["fist"] - kp["open"]))
        head = head_for_torso(
            np.array([0.0, self.plan.torso_pitch, 0.0]), self.cfg.height_nominal, self.cal, self.cfg
        )
        return OperatorSample(head, (wrists[0], wrists[1]), np.array(kps), np.zeros(3))


class ReplayOperator:
    """Replays a recorded operator stream (`teleop/operator` messages, in order)."""

    def __init__(self, frames: list[OperatorSample], rate_hz: float = 50.0) -> None:
        self.frames = frames
        self.rate_hz = rate_hz
        self._i = 0

    def reset(self, seed: int) -> None:
        self._i = 0

    def done(self) -> bool:
        return self._i >= len(self.frames)

    def sample(self, ctx: Context) -> OperatorSample | None:
        i = min(int(round(ctx.t * self.rate_hz)), len(self.frames) - 1)
        self._i = i + 1
        return self.frames[i] if self.frames else None


class KeyboardOperator:
    """A person at a desk: keys move the joystick and the active wrist (WASD: base,
    IJKL/UO: wrist x, y, z, Q/E: torso yaw, R/F: height, G: toggle grasp, TAB: hand)."""

    STEP = 0.01  # [m] per key press

    def __init__(self, mapping: MappingConfig, read_key: Callable[[], str | None]) -> None:
        self.cfg = mapping
        self.read_key = read_key
        self.cal = calibrate(SYNTHETIC_HEAD)
        self.kp = {s: named_poses(s) for s in ("left", "right")}
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.wrist = [np.array([0.25, 0.22, 0.05]), np.array([0.25, -0.22, 0.05])]
        self.side, self.closed, self.yaw, self.height = 0, [0.0, 0.0], 0.0, 0.72
        self.joy = np.zeros(3)

    def done(self) -> bool:
        return False

    def handle(self, key: str) -> None:
        moves = {"i": (0, 1), "k": (0, -1), "j": (1, 1), "l": (1, -1), "u": (2, 1), "o": (2, -1)}
        joy = {"w": (0, 1), "s": (0, -1), "a": (1, 1), "d": (1, -1)}
        if key in moves:
            axis, sign = moves[key]
            self.wrist[self.side][axis] += sign * self.STEP
        elif key in joy:
            axis, sign = joy[key]
            self.joy[axis] = float(np.clip(self.joy[axis] + 0.25 * sign, -1, 1))
        elif key == " ":
            self.joy[:] = 0
        elif key in "qe":
            self.yaw += 0.05 if key == "q" else -0.05
        elif key in "rf":
            self.height += 0.01 if key == "r" else -0.01
        elif key == "g":
            self.closed[self.side] = 1.0 - self.closed[self.side]
        elif key == "\t":
            self.side = 1 - self.side

    def sample(self, ctx: Context) -> OperatorSample | None:
        while (key := self.read_key()) is not None:
            self.handle(key)
        wrists, kps = [], []
        for s, name in enumerate(("left", "right")):
            normal = np.array([0.0, -1.0 if s == 0 else 1.0, 0.0])
            q = _hand_quat(np.array([1.0, 0.0, 0.0]), normal)
            wrists.append(wrist_to_operator(self.wrist[s], q, s, self.cal, self.cfg))
            kp = self.kp[name]
            kps.append(kp["open"] + self.closed[s] * (kp["fist"] - kp["open"]))
        head = head_for_torso(np.array([0.0, 0.0, self.yaw]), self.height, self.cal, self.cfg)
        return OperatorSample(head, (wrists[0], wrists[1]), np.array(kps), self.joy.copy())


SCRIPTED: dict[str, Callable[[MappingConfig], Operator]] = {"insert_t": ScriptedInsertT}
