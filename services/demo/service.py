"""Talker publishes `demo/chatter` at its rate; listener reads the newest and counts."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Final

import numpy as np

from common.config import ConfigError
from common.messages import Topic
from common.service import Service, ServiceConfig, Tick
from common.wire import Field, Message

log = logging.getLogger("htd.demo")


class Chatter(Message):
    count = Field("<i8")
    data = Field("<f4", ("N",), "payload; N is configurable")


CHATTER: Final = Topic("demo/chatter", Chatter)


@dataclass(frozen=True)
class TalkerConfig(ServiceConfig):
    rate_hz: float = 100.0
    payload_floats: int = 2124  # the size of two hands' tactile as float32

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.payload_floats < 0:
            raise ConfigError(f"payload_floats: {self.payload_floats} must be >= 0")


class Talker(Service[TalkerConfig]):
    name = "talker"
    config_type = TalkerConfig

    def setup(self) -> None:
        self.msg = Chatter(count=0, data=np.zeros(self.cfg.payload_floats, np.float32))

    def step(self, tick: Tick) -> None:
        self.msg.count[...] = tick.n
        self.msg.data[:] = np.float32(tick.n)
        self.publish(CHATTER, self.msg)


@dataclass(frozen=True)
class ListenerConfig(ServiceConfig):
    rate_hz: float = 50.0
    deadline_s: float = 0.1


class Listener(Service[ListenerConfig]):
    name = "listener"
    config_type = ListenerConfig

    def setup(self) -> None:
        self.chatter = self.input(
            CHATTER, deadline_s=self.cfg.deadline_s, sync_hz=TalkerConfig.rate_hz
        )
        self.last_count = -1
        self.seen = 0

    def step(self, tick: Tick) -> None:
        got = self.latest(self.chatter)
        if got.stale or got.msg is None:
            return  # the safe thing for a listener: do nothing
        if int(got.msg.count) != self.last_count:
            self.seen += 1
            self.last_count = int(got.msg.count)

    def detail(self) -> str:
        return f"last={self.last_count} seen={self.seen} " + super().detail()
