"""Synthetic bus traffic for trying and testing the viewer without the sim.

    htd synthetic --duration 5 [--bus rendezvous=tcp/127.0.0.1:7500]

publishes, at a 200 Hz tick: state/joints, state/base, both hands' tactile (a contact
sweeping over the index finger's nail) and hand force, cmd/body, target/hand at 50 Hz, the
four cameras at 30 Hz (small gradient images), and an episode start event.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np

from common import messages as M
from common.g1.rates import PHYSICS_STEP_NS as TICK_NS
from common.robot import N_HAND_ACT, N_JOINTS, N_TAXELS, TACTILE_MAX, patch
from common.wire import Message


def frame(k: int) -> list[tuple[M.Topic, Message]]:
    """The messages of tick `k` (sim time k * 5 ms)."""
    t = k * TICK_NS * 1e-9
    out: list[tuple[M.Topic, Message]] = []
    if k == 0:
        ev = M.EpisodeEvent(event=0, task=b"synthetic", seed=1, episode=0)
        out.append((M.EPISODE, ev))
    q = np.zeros(N_JOINTS)
    q[3] = q[9] = 0.3 + 0.2 * np.sin(t)  # knees
    out.append((M.JOINTS, M.JointState(q=q)))
    out.append((M.BASE, M.BaseState(pos=[0.05 * t, 0, 0.75], quat=[1, 0, 0, 0],
                                     torso_quat=[1, 0, 0, 0], gravity=[0, 0, -1])))  # fmt: skip
    for topic, i in ((M.TACTILE_LEFT, 0), (M.TACTILE_RIGHT, 1)):
        counts = np.zeros(N_TAXELS, np.uint16)
        nail = patch("index", "nail")
        row = (k // 10 + i * 6) % nail.rows
        counts[nail.start + row * nail.cols : nail.start + (row + 1) * nail.cols] = TACTILE_MAX
        out.append((topic, M.Tactile(counts=counts)))
    for topic in (M.HAND_FORCE_LEFT, M.HAND_FORCE_RIGHT):
        out.append((topic, M.HandForce(force=np.full(N_HAND_ACT, 0.5 + 0.5 * np.sin(t)))))
    if k % 4 == 0:
        out.append((M.CMD_BODY, M.BodyCommand(height=0.72)))
        out.append((M.TARGET_HAND, M.HandTarget(q=np.full((2, N_HAND_ACT), 0.3))))
    if k % 7 == 0:  # ~30 Hz
        img = np.zeros((24, 32, 3), np.uint8)
        img[..., 0] = k % 256
        img[..., 1] = np.arange(32, dtype=np.uint8)[None, :] * 8
        for cam in M.CAMERAS:
            out.append((cam, M.Image(rgb=img)))
    return out


def encoded(ticks: int) -> Iterator[tuple[str, bytes, int]]:
    """(suffix, bytes, sim_ns) of `ticks` ticks, each topic with its own sequence."""
    seq: dict[str, int] = {}
    for k in range(ticks):
        for topic, msg in frame(k):
            n = seq.get(topic.suffix, 0)
            seq[topic.suffix] = n + 1
            yield topic.suffix, msg.encode(n, k * TICK_NS, time.time_ns()), k * TICK_NS


def publish(bus_cfg: object, duration: float) -> int:
    """Publish `frame(k)` at 200 Hz of wall time for `duration` [s]."""
    from common.bus import BusConfig, ZenohBus

    assert isinstance(bus_cfg, BusConfig)
    with ZenohBus(bus_cfg) as bus:
        pubs = {t.suffix: bus.publisher(t) for t in M.TOPICS}
        print("publishing", flush=True)
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < duration:
            for topic, msg in frame(k):
                pubs[topic.suffix].put(msg, k * TICK_NS)
            k += 1
            time.sleep(max(0.0, t0 + k * TICK_NS * 1e-9 - time.monotonic()))
    print(f"published {k} ticks", flush=True)
    return 0


def add_args(p: argparse.ArgumentParser) -> None:
    """The `htd synthetic` options (the bus options are added by `htd`)."""
    p.add_argument("--duration", type=float, default=5.0, help="publish for N seconds")


def main(args: argparse.Namespace) -> int:
    from common.cli import bus_config

    return publish(bus_config(args), args.duration)
