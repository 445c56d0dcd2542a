"""Lockstep ticking with two services in separate processes over a real zenoh session."""

from __future__ import annotations

import subprocess

import pytest

from common.bus import BusConfig, ZenohBus
from common.clock import LockstepDriver, Schedule
from common.messages import TARGET_UPPER
from tests.conftest import ROOT, htd_cmd


def start(procs: list, rendezvous: str, node: str, name: str, rate: float, sync: float) -> None:
    args = [
        "run",
        f"tests.nodes:{node}",
        "--name",
        name,
        "--bus",
        f"rendezvous={rendezvous}",
        "--set",
        "clock=lockstep",
        "--set",
        f"rate_hz={rate}",
        "--set",
        f"sync_hz={sync}",
    ]
    procs.append(subprocess.Popen(htd_cmd(*args), cwd=ROOT))


def run_steps(rendezvous: str, required: dict[str, float], steps: int) -> tuple[dict, list]:
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        out = bus.subscriber(TARGET_UPPER, mode="fifo", depth=4096)
        driver = LockstepDriver(bus, 200, required, timeout_s=10.0)
        assert driver.wait_for_services(timeout_s=30) == set()
        missing = [driver.tick(s).missing for s in range(steps)]
        seen = {}
        while (m := out.try_recv()) is not None:
            seen[int(m.q[0])] = (m.sim_ns, int(m.q[1]), bool(m.q[2]))
        return seen, missing


@pytest.mark.parametrize("producer_hz", [50.0, 30.0])
def test_consumer_sees_the_producers_output_of_the_same_tick(
    procs: list, rendezvous: str, producer_hz: float
) -> None:
    start(procs, rendezvous, "Producer", "producer", producer_hz, producer_hz)
    start(procs, rendezvous, "Consumer", "consumer", 50.0, producer_hz)
    seen, missing = run_steps(rendezvous, {"producer": producer_hz, "consumer": 50.0}, 200)
    assert all(m == () for m in missing), "every due service answered every tick"
    prod = Schedule(producer_hz, 200)
    due = [s for s in range(200) if s % 4 == 0]
    assert sorted(seen) == due
    for s in due:
        sim_ns, saw, stale = seen[s]
        assert sim_ns == s * 5_000_000
        assert saw == prod.last_at_or_before(s), f"step {s}: saw producer step {saw}"
        assert not stale


def test_a_missing_service_times_out_and_is_reported(rendezvous: str) -> None:
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        driver = LockstepDriver(bus, 200, {"ghost": 50.0}, timeout_s=0.05)
        r = driver.tick(0)
        assert r.missing == ("ghost",)
        assert driver.tick(1).missing == ()  # not due at step 1
        assert driver.timeouts["ghost"] == 1
