"""Upper-body disturbance for LBC training: arm joint targets for N robots at 50 Hz.

The paper replays AMASS arm motions retargeted to the G1; AMASS cannot be downloaded here,
so by default each robot follows smooth random trajectories (minimum-jerk moves between
random postures within `fraction` of each joint's range around the default pose, each move
`period_s` long). When recordings are given (`ArmConfig.mcap`), a share `replay_prob` of
the episodes instead replays the 14 arm columns of `state/joints` from the project's own
MCAP files (resampled to 50 Hz, a random clip and start per episode, looped).

`ArmTrajectory` is the same kind of motion for one robot as a function of time, with a fixed
move length and no replay: the disturbance of the LBC tracking bench, its range sweep and
the `lbc-exercise` service (services/lbc). Both draw their postures in `posture_range`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import robot
from common.spatial import min_jerk

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ArmConfig:
    fraction: float = 0.35
    period_s: tuple[float, float] = (1.0, 2.5)
    mcap: str = ""  # a .mcap file or a folder of them; "" = random trajectories only
    replay_prob: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction <= 1.0 or not 0.0 <= self.replay_prob <= 1.0:
            raise ValueError("ArmConfig: fraction and replay_prob must be in [0, 1]")
        if not 0.0 < self.period_s[0] <= self.period_s[1]:
            raise ValueError(f"ArmConfig.period_s must be 0 < low <= high, got {self.period_s}")


def load_arm_clips(source: str | Path, rate_hz: float = 50.0) -> list[np.ndarray]:
    """(T, 14) arm joint positions of each recording's `state/joints`, resampled to rate_hz
    (newest message at or before each tick). Files without the stream are skipped."""
    from mcap.reader import make_reader

    from common.mcap_format import MESSAGE_ENCODING
    from common.messages import JointState
    from common.wire import decode_any

    p = Path(source)
    files = [p] if p.is_file() else sorted(p.rglob("*.mcap"))
    clips = []
    for f in files:
        stamps, rows = [], []
        with open(f, "rb") as fh:
            for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
                if channel.message_encoding != MESSAGE_ENCODING:
                    continue
                if not channel.topic.endswith("/state/joints"):
                    continue
                js = decode_any(msg.data)
                if isinstance(js, JointState):
                    stamps.append(msg.publish_time)
                    rows.append(np.array(js.q[robot.UPPER], np.float64))
        if len(rows) < 2:
            log.info("%s: no state/joints stream, skipped", f)
            continue
        order = np.argsort(stamps, kind="stable")
        t = np.asarray(stamps, np.int64)[order]
        q = np.stack(rows)[order]
        ticks = np.arange(t[0], t[-1] + 1, int(1e9 / rate_hz))
        clips.append(q[np.searchsorted(t, ticks, side="right") - 1])
    return clips


def posture_range(limits: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (14,): `fraction` of each arm joint's range (`limits`, (14, 2) [rad])
    about the default pose, cut to the limits."""
    default = np.array(robot.DEFAULT_POSE[robot.UPPER])
    half = fraction * (limits[:, 1] - limits[:, 0]) / 2
    return np.maximum(default - half, limits[:, 0]), np.minimum(default + half, limits[:, 1])


class ArmTrajectory:
    """One robot's arm targets at time t [s] (`arms(t)`, t not decreasing): minimum-jerk
    moves between random postures (`posture_range`), each `period_s` long, from the default
    pose."""

    def __init__(self, rng: np.random.Generator, rng_limits: np.ndarray, fraction: float,
                 period_s: float = 1.5) -> None:  # fmt: skip
        self.rng, self.period = rng, period_s
        self.lo, self.hi = posture_range(rng_limits, fraction)
        self.a = np.array(robot.DEFAULT_POSE[robot.UPPER])
        self.b = self._draw()
        self.t0 = 0.0

    def _draw(self) -> np.ndarray:
        return self.rng.uniform(self.lo, self.hi)

    def __call__(self, t: float) -> np.ndarray:
        while t - self.t0 >= self.period:
            self.a, self.b, self.t0 = self.b, self._draw(), self.t0 + self.period
        s = (t - self.t0) / self.period
        return self.a + (self.b - self.a) * min_jerk(s)


class ArmMotion:
    """Arm targets for N robots; `reset(ids)` at episode starts, `step()` every 50 Hz tick."""

    def __init__(self, cfg: ArmConfig, n: int, limits: np.ndarray, rng: np.random.Generator,
                 dt: float = 0.02, clips: list[np.ndarray] | None = None) -> None:  # fmt: skip
        self.cfg, self.n, self.dt, self.rng = cfg, n, dt, rng
        self.default = np.array(robot.DEFAULT_POSE[robot.UPPER])
        self.lo, self.hi = posture_range(limits, cfg.fraction)
        self.limits = limits
        self.clips = clips or []
        self.a = np.tile(self.default, (n, 1))
        self.b = np.tile(self.default, (n, 1))
        self.t = np.zeros(n)
        self.period = np.ones(n)
        self.clip = np.full(n, -1)  # index into clips, -1 = random trajectory
        self.frame = np.zeros(n, np.int64)
        self.reset(np.arange(n))

    def reset(self, ids: np.ndarray) -> None:
        m = len(ids)
        self.a[ids] = self.default
        self.b[ids] = self.rng.uniform(self.lo, self.hi, size=(m, len(self.default)))
        self.t[ids] = 0.0
        self.period[ids] = self.rng.uniform(*self.cfg.period_s, size=m)
        self.clip[ids] = -1
        if self.clips:
            replay = self.rng.random(m) < self.cfg.replay_prob
            which = self.rng.integers(len(self.clips), size=m)
            for i, r, c in zip(ids, replay, which, strict=True):
                if r:
                    self.clip[i] = c
                    self.frame[i] = self.rng.integers(len(self.clips[c]))

    def current(self) -> np.ndarray:
        """(N, 14) arm targets now."""
        s = np.clip(self.t / self.period, 0.0, 1.0)[:, None]
        out = self.a + (self.b - self.a) * min_jerk(s)
        for i in np.flatnonzero(self.clip >= 0):
            clip = self.clips[self.clip[i]]
            out[i] = clip[self.frame[i] % len(clip)]
        return np.clip(out, self.limits[:, 0], self.limits[:, 1])

    def step(self) -> np.ndarray:
        """Advance one tick; returns the (N, 14) targets for this tick."""
        out = self.current()
        self.t += self.dt
        self.frame += 1
        done = np.flatnonzero(self.t >= self.period)
        if len(done):
            self.a[done] = self.b[done]
            self.b[done] = self.rng.uniform(self.lo, self.hi, size=(len(done), len(self.default)))
            self.t[done] = 0.0
            self.period[done] = self.rng.uniform(*self.cfg.period_s, size=len(done))
        return out
