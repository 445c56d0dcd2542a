"""A trivial controller: holds the default pose (body) and open hands, at 50 Hz.

For component tests and `htd up sim-lockstep`; it is not a balance controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import robot
from common.messages import (
    JOINTS,
    TARGET_HAND,
    TARGET_LOWER,
    TARGET_UPPER,
    HandTarget,
    LowerTarget,
    UpperTarget,
)
from common.service import Service, ServiceConfig, Tick


@dataclass(frozen=True)
class HoldConfig(ServiceConfig):
    rate_hz: float = 50.0


class HoldService(Service[HoldConfig]):
    name = "hold"
    config_type = HoldConfig

    def setup(self) -> None:
        pose = np.asarray(robot.DEFAULT_POSE, np.float64)
        self.lower = LowerTarget(q=pose[robot.LOWER])
        self.upper = UpperTarget(q=pose[robot.UPPER])
        self.hand = HandTarget(q=np.zeros((2, robot.N_HAND_ACT)))
        # in lockstep, tick on the state of the same step (the sim publishes it at 50 Hz)
        self.state = self.input(JOINTS, deadline_s=0.1, sync_hz=50.0)

    def step(self, tick: Tick) -> None:
        self.publish(TARGET_LOWER, self.lower)
        self.publish(TARGET_UPPER, self.upper)
        self.publish(TARGET_HAND, self.hand)
