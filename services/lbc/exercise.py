"""An LBC exerciser: random body commands and arm motion on the bus, in lockstep or realtime.

`htd up lbc-lockstep` runs it with the sim (free base) and the LBC: the benchmark's
disturbance (`services.lbc.bench`) through the real services and processes. Each tick it
publishes

- `cmd/body`: a command drawn uniformly from the command ranges (DESIGN §5), redrawn every
  `resample_s` and at the start of each episode (after a fall the sim resets the robot and
  starts one: the command that made it fall does not run on); with `velocity = "zero"`
  (default: the `model` backend does not walk) the base velocity stays 0, with "sample" it
  is drawn like the other fields; with `torso = "neutral"` the command stays the neutral
  stand (only the arms move: `htd chaos`'s fall-free baseline);
- `target/upper`: minimum-jerk moves between random arm postures within `arm_fraction` of
  each joint's range around the default pose (the role IK has in teleoperation).

Watch it with `htd echo state/base` or `htd view`; the sim's `fall` end rule
(`end_on`) starts a new episode when the robot falls, and `htd ps` shows the episode count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from common import robot
from common.commands import HIGH, LOW, NEUTRAL, sample_command
from common.config import ConfigError
from common.messages import CMD_BODY, TARGET_UPPER, BodyCommand, EpisodeEvent, UpperTarget
from common.service import Service, ServiceConfig, Tick
from training.lbc.arm_motion import ArmTrajectory


@dataclass(frozen=True)
class ExerciseConfig(ServiceConfig):
    rate_hz: float = 50.0
    seed: int = 0
    resample_s: float = 4.0
    velocity: Literal["zero", "sample"] = "zero"
    torso: Literal["sample", "neutral"] = "sample"  # "neutral": stand (DESIGN §4b), arms move
    arm_fraction: float = 0.25

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.velocity not in ("zero", "sample"):
            raise ConfigError(f"velocity: {self.velocity!r}; valid: 'zero', 'sample'")
        if self.torso not in ("sample", "neutral"):
            raise ConfigError(f"torso: {self.torso!r}; valid: 'sample', 'neutral'")
        if self.resample_s <= 0:
            raise ConfigError(f"resample_s: {self.resample_s}; must be > 0")
        if not 0.0 <= self.arm_fraction <= 1.0:
            raise ConfigError(f"arm_fraction: {self.arm_fraction}; must be in [0, 1]")


class ExerciseService(Service[ExerciseConfig]):
    name = "exercise"
    config_type = ExerciseConfig

    def setup(self) -> None:
        from common.g1.lbc_model import build_lbc_model

        c = self.cfg
        m = build_lbc_model().model
        ids = [m.joint(n).id for n in robot.BODY_JOINTS]
        limits = m.jnt_range[ids][robot.UPPER]
        self.rng = np.random.default_rng(c.seed)
        self.arms = ArmTrajectory(self.rng, limits, c.arm_fraction)
        self.every = max(1, round(c.resample_s * c.rate_hz))
        self.next_draw = 0  # tick of the next command
        self.drawn_ns = -1  # sim time of the tick the command was drawn at [ns]
        self.commands = 0
        self.cmd = BodyCommand()
        self.upper = UpperTarget()

    def episode_started(self, event: EpisodeEvent) -> None:
        """A new episode (the first, or the sim's reset after a fall): a new command at this
        tick, unless the current one was drawn at or after the episode's start."""
        if event.sim_ns > self.drawn_ns:
            self.next_draw = self.ticks

    def _draw(self) -> None:
        c = sample_command(self.rng, LOW, HIGH) if self.cfg.torso == "sample" else NEUTRAL
        vel = [c.vx, c.vy, c.wz] if self.cfg.velocity == "sample" else [0.0, 0.0, 0.0]
        self.cmd = BodyCommand(vel=np.array(vel), rpy=np.array([c.roll, c.pitch, c.yaw]),
                               height=c.height)  # fmt: skip
        self.commands += 1

    def step(self, tick: Tick) -> None:
        if tick.n >= self.next_draw:
            self._draw()
            self.next_draw, self.drawn_ns = tick.n + self.every, tick.sim_ns
        self.upper.q[:] = self.arms(tick.n / self.cfg.rate_hz)
        self.publish(CMD_BODY, self.cmd)
        self.publish(TARGET_UPPER, self.upper)

    def detail(self) -> str:
        return f"commands {self.commands}"
