"""The `rl` backend: runs a deployable student policy (MLP) from a checkpoint directory.

The checkpoint, its observation/action contract and its validation are training's
(training/lbc/student.py); which runtime runs it, ONNX Runtime or PyTorch, and the checks
that policy.onnx is this checkpoint's export, are `StudentRuntime`'s (training/lbc/infer.py,
`runtime` = "auto", "onnx" or "torch"). Here: the 160-dim observation built from the
measured state each tick (`ObsBuilder`, in the layout of student.py), and the action turned
into targets, default + action_scale * a, in BODY_JOINTS[LOWER] order.
"""

from __future__ import annotations

import os
from collections import deque

import numpy as np

from common import robot
from common.commands import Command
from training.lbc.infer import StudentRuntime
from training.lbc.student import ACTION_DIM, ACTION_SCALE, PROPRIO_BLOCKS

from .backend import Proprio


class ObsBuilder:
    """Builds the 160-dim student observation; keeps the last action and 2 steps of history."""

    def __init__(self, obs_scale: dict[str, float] | None = None) -> None:
        self.scale = {n: 1.0 for n, _ in PROPRIO_BLOCKS} | {"command": 1.0}
        self.scale |= obs_scale or {}
        self.default = np.array(robot.DEFAULT_POSE[robot.LOWER])
        self.last_action = np.zeros(ACTION_DIM)
        self.history: deque[np.ndarray] = deque(maxlen=2)

    def proprio(self, p: Proprio) -> np.ndarray:
        """(51,) ang_vel, gravity, q - default, dq, last action; scaled."""
        s = self.scale
        return np.concatenate([
            p.base_ang_vel * s["ang_vel"], p.gravity * s["gravity"],
            (p.q[robot.LOWER] - self.default) * s["q"], p.dq[robot.LOWER] * s["dq"],
            self.last_action * s["action"],
        ])  # fmt: skip

    def reset(self, p: Proprio) -> None:
        self.last_action = np.zeros(ACTION_DIM)
        self.history.clear()
        now = self.proprio(p)
        self.history.extend([now, now])

    def build(self, cmd: Command, p: Proprio) -> np.ndarray:
        """(160,) float32 observation for this tick; call `push` with the action after."""
        if len(self.history) < 2:
            self.reset(p)
        now = self.proprio(p)
        c = cmd.as_array() * self.scale["command"]
        obs = np.concatenate([now[:6], c, now[6:], self.history[-1], self.history[-2]])
        self._now = now
        return obs.astype(np.float32)

    def push(self, action: np.ndarray) -> None:
        """Record this tick's action and shift the history."""
        self.history.append(self._now)
        self.last_action = np.asarray(action, np.float64).copy()


class RLBackend:
    """Runs a student checkpoint at 50 Hz (see the module docstring)."""

    name = "rl"

    def __init__(self, checkpoint: str | os.PathLike[str], threads: int = 1,
                 runtime: str = "auto") -> None:  # fmt: skip
        """threads, runtime: as `StudentRuntime` takes them (one thread by default)."""
        self.student = StudentRuntime(checkpoint, threads, runtime)
        self.checkpoint, self.runtime = self.student.checkpoint, self.student.runtime
        self.obs = ObsBuilder(self.student.spec.get("obs_scale"))
        self.default = np.array(robot.DEFAULT_POSE[robot.LOWER])

    def reset(self, p: Proprio) -> None:
        self.obs.reset(p)

    def act(self, cmd: Command, p: Proprio) -> np.ndarray:
        obs = self.obs.build(cmd, p)
        a = self.student(obs)
        a = np.where(np.isfinite(a), a, 0.0)
        self.obs.push(a)
        return self.default + ACTION_SCALE * a

    def detail(self) -> str:
        return f"rl ({self.runtime}): {self.checkpoint}"
