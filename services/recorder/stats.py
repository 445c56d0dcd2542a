"""What the recorder received, per key: messages, sequence gaps, malformed buffers.

A *gap* is a message missing by sequence number: the next message of a key carries a
sequence number more than one above the previous one (the wire header's per-publisher
counter). A sequence number at or below the previous one is a *restart* (the publisher
restarted, or a second publisher shares the key), not a gap.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field


@dataclass
class KeyStats:
    received: int = 0  # valid messages
    gaps: int = 0  # messages missing by sequence number
    restarts: int = 0  # sequence went backwards
    bytes: int = 0  # bus bytes of the valid messages
    bad: Counter[str] = field(default_factory=Counter)  # malformed buffers by reason

    def as_dict(self) -> dict[str, object]:
        return {
            "received": self.received,
            "gaps": self.gaps,
            "restarts": self.restarts,
            "bytes": self.bytes,
            "bad": sum(self.bad.values()),
            "bad_by_reason": dict(self.bad),
        }


@dataclass
class Stats:
    """Accounting over a window: one file, or the whole session."""

    keys: dict[str, KeyStats] = field(default_factory=dict)
    held_dropped: int = 0  # received outside an episode and older than hold_s
    not_written: int = 0  # received while recording was stopped by a write error
    #: episodes with no file: their start never arrived (by the sim's episode numbers)
    episodes_missed: int = 0

    def key(self, key: str) -> KeyStats:
        ks = self.keys.get(key)
        if ks is None:
            ks = self.keys[key] = KeyStats()
        return ks

    @property
    def received(self) -> int:
        return sum(k.received for k in self.keys.values())

    @property
    def gaps(self) -> int:
        return sum(k.gaps for k in self.keys.values())

    @property
    def bad(self) -> int:
        return sum(sum(k.bad.values()) for k in self.keys.values())

    @property
    def bytes(self) -> int:
        return sum(k.bytes for k in self.keys.values())

    def metadata(self) -> dict[str, str]:
        """The `recorder_stats` metadata record: totals, then one JSON entry per key."""
        out = {
            "received": str(self.received),
            "gaps": str(self.gaps),
            "bad": str(self.bad),
            "restarts": str(sum(k.restarts for k in self.keys.values())),
            "held_dropped": str(self.held_dropped),
            "not_written": str(self.not_written),
            "episodes_missed": str(self.episodes_missed),
        }
        for key in sorted(self.keys):
            out[key] = json.dumps(self.keys[key].as_dict(), sort_keys=True)
        return out


class SeqTracker:
    """The last sequence number per key, across files."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}

    def see(self, key: str, seq: int) -> tuple[int, bool]:
        """Record `seq` on `key`; return (messages missing before it, whether it restarted)."""
        last = self._last.get(key)
        self._last[key] = seq
        if last is None:
            return 0, False
        if seq > last + 1:
            return seq - last - 1, False
        return 0, seq <= last
