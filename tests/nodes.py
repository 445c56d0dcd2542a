"""Small services used by the cross-process tests (run with `htd run tests.nodes:NAME`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.messages import TARGET_LOWER, TARGET_UPPER, LowerTarget, UpperTarget
from common.service import Service, ServiceConfig, Tick


@dataclass(frozen=True)
class NodeConfig(ServiceConfig):
    sync_hz: float = 50.0  # the producer's rate, for the consumer's synced input
    work_s: float = 0.0  # pretend work per tick


class Producer(Service[NodeConfig]):
    """Publishes target/lower with q[0] = the physics step of its tick."""

    name = "producer"
    config_type = NodeConfig

    def setup(self) -> None:
        self.msg = LowerTarget()

    def step(self, tick: Tick) -> None:
        if self.cfg.work_s:
            time.sleep(self.cfg.work_s)
        self.msg.q[0] = tick.step
        self.publish(TARGET_LOWER, self.msg)


class Consumer(Service[NodeConfig]):
    """Publishes target/upper with q = [its step, the producer step it saw, stale]."""

    name = "consumer"
    config_type = NodeConfig

    def setup(self) -> None:
        self.lower = self.input(TARGET_LOWER, deadline_s=0.05, sync_hz=self.cfg.sync_hz)
        self.msg = UpperTarget()

    def step(self, tick: Tick) -> None:
        got = self.latest(self.lower)
        self.msg.q[:] = 0
        self.msg.q[0] = tick.step
        self.msg.q[1] = got.msg.q[0] if got.msg is not None else -1
        self.msg.q[2] = float(got.stale)
        self.publish(TARGET_UPPER, self.msg)


class Sleeper(Service[NodeConfig]):
    """Does nothing; for liveliness tests."""

    name = "sleeper"
    config_type = NodeConfig

    def step(self, tick: Tick) -> None:
        np.zeros(1)


@dataclass(frozen=True)
class CommanderConfig(ServiceConfig):
    wrist_pos: tuple[tuple[float, float, float], ...] = ((0.3, 0.2, 0.05), (0.3, -0.2, 0.05))
    wrist_quat: tuple[tuple[float, float, float, float], ...] = ((1, 0, 0, 0), (1, 0, 0, 0))
    hands: tuple[str, str] = ("open", "open")  # named keypoint poses of each hand


class Commander(Service[CommanderConfig]):
    """Publishes constant cmd/wrist and cmd/hand every tick (a lockstep commander)."""

    name = "commander"
    config_type = CommanderConfig

    def setup(self) -> None:
        from common.messages import HandCommand, WristCommand
        from services.retarget.keypoints import named_poses

        kp = [named_poses(s)[n] for s, n in zip(("left", "right"), self.cfg.hands, strict=True)]
        self.wrist = WristCommand(
            pos=np.array(self.cfg.wrist_pos), quat=np.array(self.cfg.wrist_quat)
        )
        self.hand = HandCommand(keypoints=np.array(kp))

    def step(self, tick: Tick) -> None:
        from common.messages import CMD_HAND, CMD_WRIST

        self.publish(CMD_WRIST, self.wrist)
        self.publish(CMD_HAND, self.hand)
