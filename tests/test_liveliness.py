"""Presence: a service's liveliness token appears on start and vanishes when it dies."""

from __future__ import annotations

import os
import signal
import subprocess
import time

from common.bus import BusConfig, ZenohBus
from tests.conftest import ROOT, htd_cmd, wait_for


def _start(procs: list, rendezvous: str, name: str) -> subprocess.Popen:
    p = subprocess.Popen(
        htd_cmd(
            "run",
            "tests.nodes:Sleeper",
            "--name",
            name,
            "--bus",
            f"rendezvous={rendezvous}",
            "--set",
            "rate_hz=20",
        ),
        cwd=ROOT,
    )
    procs.append(p)
    return p


def test_kill_clean_exit_and_freeze_are_seen(procs, rendezvous) -> None:
    killed = _start(procs, rendezvous, "killed")
    termed = _start(procs, rendezvous, "termed")
    frozen = _start(procs, rendezvous, "frozen")
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        w = bus.watch_alive()
        assert wait_for(lambda: {"killed", "termed", "frozen"} <= w.poll(), timeout=30)

        termed.send_signal(signal.SIGTERM)
        assert termed.wait(timeout=10) == 0, "SIGTERM: clean exit with code 0"
        assert wait_for(lambda: "termed" not in w.poll(), timeout=5)

        t0 = time.monotonic()
        os.kill(killed.pid, signal.SIGKILL)
        assert wait_for(lambda: "killed" not in w.poll(), timeout=5)
        assert time.monotonic() - t0 < 2.0

        t0 = time.monotonic()
        os.kill(frozen.pid, signal.SIGSTOP)
        try:
            assert wait_for(lambda: "frozen" not in w.poll(), timeout=8)
            took = time.monotonic() - t0
            assert took < 4.0, f"a hung service vanishes within its lease (took {took:.1f}s)"
        finally:
            os.kill(frozen.pid, signal.SIGCONT)
        assert "frozen" not in bus.alive()
