"""Where the viewer's buffers come from: a recorder MCAP file, or the live bus.

Both yield `(suffix, bytes, recv_ns)`: the key under `htd/<robot>/`, the exact bus bytes
and the receive wall time [ns] (the MCAP log_time, or now).

Live, the viewer must never slow the bus down. Publishers use congestion control BLOCK,
so a subscriber whose bounded FIFO is full would push back on them; the viewer therefore
subscribes `htd/<robot>/**` with a zenoh RingChannel, which under overload drops the oldest
buffers instead (counted as `missed`, from sequence gaps per key). Episode events, which
must not be lost, come through a FIFO subscription of their own.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import zenoh
from mcap.reader import make_reader

from common.bus import ZenohBus, key_of
from common.mcap_format import MESSAGE_ENCODING
from common.messages import EPISODE
from common.wire import WireError, read_header


def split_key(key: str) -> tuple[str, str] | None:
    """`htd/<robot>/<suffix>` -> (robot, suffix), or None for another key."""
    parts = key.split("/", 2)
    if len(parts) != 3 or parts[0] != "htd" or not parts[2]:
        return None
    return parts[1], parts[2]


def mcap_messages(path: str | Path, robot: str | None = None) -> Iterator[tuple[str, bytes, int]]:
    """(suffix, bytes, log_time) of every bus message in a recorder MCAP file, in log-time
    order. Only `htd-wire/1` channels on `htd/...` keys (of `robot`, if given) are read."""
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding != MESSAGE_ENCODING:
                continue  # e.g. the recorder's /foxglove/* copies
            parts = split_key(channel.topic)
            if parts is None or (robot is not None and parts[0] != robot):
                continue
            yield parts[1], bytes(message.data), int(message.log_time)


class LiveSource:
    """Raw buffers from the bus, never applying back-pressure (see module doc)."""

    def __init__(self, bus: ZenohBus, ring: int = 512, episode_depth: int = 256) -> None:
        robot = bus.cfg.robot
        self.prefix = f"htd/{robot}/"
        self._all = bus.session.declare_subscriber(
            f"htd/{robot}/**", zenoh.handlers.RingChannel(ring)
        )
        self._episode = bus.session.declare_subscriber(
            key_of(robot, EPISODE), zenoh.handlers.FifoChannel(episode_depth)
        )
        self._seq: dict[str, int] = {}
        self.received: Counter[str] = Counter()
        self.missed: Counter[str] = Counter()  # sequence gaps: overwritten in the ring

    def poll(self, budget: int = 256) -> list[tuple[str, bytes, int]]:
        """Up to `budget` buffers that arrived since the last call (episode events first)."""
        out: list[tuple[str, bytes, int]] = []
        for sub, skip_episode in ((self._episode, False), (self._all, True)):
            while len(out) < budget:
                sample = sub.try_recv()
                if sample is None:
                    break
                suffix = str(sample.key_expr).removeprefix(self.prefix)
                if skip_episode and suffix == EPISODE.suffix:
                    continue
                data = sample.payload.to_bytes()
                self._count(suffix, data)
                out.append((suffix, data, time.time_ns()))
        return out

    def _count(self, suffix: str, data: bytes) -> None:
        self.received[suffix] += 1
        try:
            seq = int(read_header(data)[4])
        except WireError:
            return
        last = self._seq.get(suffix)
        if last is not None and seq > last + 1:
            self.missed[suffix] += seq - last - 1
        self._seq[suffix] = seq

    def close(self) -> None:
        self._all.undeclare()
        self._episode.undeclare()
