"""The LBC exerciser driven tick by tick on an in-process bus: commands are held for
`resample_s`, and a new one is drawn when an episode starts (the sim's reset after a fall)."""

from __future__ import annotations

import time

import numpy as np

from common import messages as m
from common.bus import BusConfig
from common.membus import MemBus
from common.service import Tick
from services.lbc.exercise import ExerciseConfig, ExerciseService

PERIOD_NS = 20_000_000  # 50 Hz


def started_at(sim_ns: int) -> m.EpisodeEvent:
    """An episode start event as received: the header's sim stamp set."""
    return m.EpisodeEvent.decode(m.EpisodeEvent(event=0, seed=1).encode(sim_ns=sim_ns))


def test_a_new_command_when_an_episode_starts_after_a_fall() -> None:
    bus = MemBus()
    cfg = ExerciseConfig(clock="lockstep", resample_s=1.0, bus=BusConfig(rendezvous=""))
    svc = ExerciseService(cfg, bus)
    svc.setup()
    out = bus.subscriber(m.CMD_BODY, mode="fifo", depth=1000)

    def tick(k: int) -> np.ndarray:
        svc.run_tick(Tick(k, k * PERIOD_NS, time.time_ns(), k * 4), None)
        return np.asarray(out.try_recv().rpy).copy()  # type: ignore[union-attr]

    svc.episode_started(started_at(0))  # the first episode, before tick 0
    first = [tick(k) for k in range(30)]
    assert all(np.array_equal(c, first[0]) for c in first) and svc.commands == 1
    svc.episode_started(started_at(30 * PERIOD_NS))  # fallen and reset mid-window
    second = [tick(k) for k in range(30, 80)]
    assert not np.array_equal(second[0], first[0]), "a new command at once after the reset"
    assert all(np.array_equal(c, second[0]) for c in second), "held for resample_s = 50 ticks"
    assert svc.commands == 2
    svc.episode_started(started_at(0))  # late news of an episode older than this command
    third = tick(80)
    assert svc.commands == 3 and not np.array_equal(third, second[0]), "the regular redraw"
    svc.episode_started(started_at(80 * PERIOD_NS))  # the command was drawn at its start
    assert np.array_equal(tick(81), third) and svc.commands == 3


def test_torso_neutral_keeps_the_standing_command_and_moves_the_arms() -> None:
    from common.commands import NEUTRAL
    from common.config import ConfigError

    bus = MemBus()
    cfg = ExerciseConfig(clock="lockstep", resample_s=0.1, torso="neutral",
                         bus=BusConfig(rendezvous=""))  # fmt: skip
    svc = ExerciseService(cfg, bus)
    svc.setup()
    body = bus.subscriber(m.CMD_BODY, mode="fifo", depth=1000)
    upper = bus.subscriber(m.TARGET_UPPER, mode="fifo", depth=1000)
    for k in range(40):  # eight redraws
        svc.run_tick(Tick(k, k * PERIOD_NS, time.time_ns(), k * 4), None)
    cmds = list(iter(body.try_recv, None))
    arms = [np.asarray(u.q).copy() for u in iter(upper.try_recv, None)]
    assert len(cmds) == 40 and all(float(c.height) == NEUTRAL.height for c in cmds)
    assert all(not np.asarray(c.rpy).any() and not np.asarray(c.vel).any() for c in cmds)
    assert not np.allclose(arms[0], arms[-1])  # the arms still move
    import pytest

    with pytest.raises(ConfigError, match="torso: 'tilt'; valid: 'sample', 'neutral'"):
        ExerciseConfig(torso="tilt")  # type: ignore[arg-type]
