"""Body commands: ranges (DESIGN §5), clamping with counters, the neutral command.

A `Command` is the LBC's view of `cmd/body` in the order of the policy observation
(DESIGN §4b): vx, vy, wz, height, roll, pitch, yaw.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final, NamedTuple

import numpy as np


class Command(NamedTuple):
    """A body command. vx, vy [m/s] in the yaw-aligned base frame, wz [rad/s]; height [m]
    of the torso (see docs/lbc.md); roll, pitch, yaw [rad] of the torso in the pelvis
    heading frame (intrinsic XYZ)."""

    vx: float
    vy: float
    wz: float
    height: float
    roll: float
    pitch: float
    yaw: float

    def as_array(self) -> np.ndarray:
        """(7,) float64 in observation order."""
        return np.array(self, np.float64)

    @property
    def moving(self) -> bool:
        return bool(abs(self.vx) > 1e-3 or abs(self.vy) > 1e-3 or abs(self.wz) > 1e-3)


FIELDS: Final = Command._fields
#: Paper appendix Table "Command ranges" (DESIGN §5), in Command order.
LOW: Final = Command(vx=-0.5, vy=-0.5, wz=-1.57, height=0.35, roll=-0.7, pitch=-0.52, yaw=-1.57)
HIGH: Final = Command(vx=0.5, vy=0.5, wz=1.57, height=0.8, roll=0.7, pitch=1.57, yaw=1.57)
#: DESIGN §4b neutral command: stand still, upright, torso at 0.72 m.
NEUTRAL: Final = Command(0.0, 0.0, 0.0, 0.72, 0.0, 0.0, 0.0)


@dataclass
class CommandCounters:
    """How many commands were clamped (any field out of range) or had a non-finite field
    (that field replaced by its neutral value), per field and in total."""

    clamped: int = 0
    nonfinite: int = 0
    per_field: dict[str, int] = field(default_factory=lambda: dict.fromkeys(FIELDS, 0))


def clamp_command(values: np.ndarray, counters: CommandCounters | None = None) -> Command:
    """Clamp a (7,) command in Command order into the ranges; NaN/inf -> neutral value.

    Counts into `counters` (if given): one per command clamped, one per command with a
    non-finite field, and per field either way.
    """
    v = np.asarray(values, np.float64).reshape(-1)
    if v.shape != (7,):
        raise ValueError(f"command must have 7 values {FIELDS}, got shape {v.shape}")
    neutral = np.array(NEUTRAL)
    bad = ~np.isfinite(v)
    v = np.where(bad, neutral, v)
    out = np.clip(v, np.array(LOW), np.array(HIGH))
    clipped = out != v
    if counters is not None:
        counters.nonfinite += int(bad.any())
        counters.clamped += int(clipped.any())
        for i in np.flatnonzero(bad | clipped):
            counters.per_field[FIELDS[i]] += 1
    return Command(*(float(x) for x in out))


def from_body_command(vel: np.ndarray, rpy: np.ndarray, height: float) -> np.ndarray:
    """The (7,) Command-order vector of a BodyCommand's fields (unclamped)."""
    return np.array([vel[0], vel[1], vel[2], height, rpy[0], rpy[1], rpy[2]], np.float64)


def sample_command(rng: np.random.Generator, low: Command = LOW, high: Command = HIGH) -> Command:
    """A command drawn uniformly from [low, high] per field (as in LBC training)."""
    return Command(*(float(x) for x in rng.uniform(np.array(low), np.array(high))))
