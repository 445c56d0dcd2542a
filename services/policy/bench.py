"""`htd bench hotswap --json [--tiny --swaps 10]`: hot swaps under load.

The policy service runs as its own process in realtime, on a bus of its own (a fresh
rendezvous port). This process plays the sim: it publishes synthetic observations at the
sim's rates (state and senses 50 Hz, four cameras 30 Hz, 160x120 as the sim renders)
and listens to `policy/chunk` and `policy/status`. After a warm-up it sends `--swaps`
PolicyLoad requests cycling through B, X, A (A and B: two valid checkpoints of the same
spec, A running first; X: a truncated model.safetensors), waiting for each answer.

- swap latency: request sent -> the status that counts the swap (load and validation in
  the service's background thread, then the swap at the next tick);
- missed_ticks: 30 Hz inference ticks without a chunk over the measured window, i.e.
  round(window * 30) + 1 - chunks received (a late chunk is not missed; a skipped one is);
- bad_refused: corrupt requests the service refused (every one should be).

The checkpoints are freshly initialized models (`synthetic.random_checkpoint`) of the
chosen preset at its default size (`--tiny` for the test-sized model).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.bus import BusConfig, ZenohBus
from common.clock import RateClock, Schedule
from common.net import free_port
from common.wire import text

from .random_checkpoint import observation_messages, random_checkpoint

STATE_TOPICS = (m.JOINTS, m.BASE, m.TACTILE_LEFT, m.TACTILE_RIGHT, m.HAND_FORCE_LEFT,
                m.HAND_FORCE_RIGHT)  # fmt: skip


def make_checkpoints(folder: Path, preset_name: str, tiny: bool) -> dict[str, Path]:
    from training.models import preset
    from training.synthetic_episodes import tiny_model

    cfg = preset(preset_name, **(tiny_model() if tiny else {}))
    a = random_checkpoint(folder / "a", cfg, seed=0, step=100)
    b = random_checkpoint(folder / "b", cfg, seed=1, step=200)
    bad = folder / "bad"
    shutil.copytree(a, bad)
    w = bad / "model.safetensors"
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])  # truncated mid-file
    return {"a": a, "b": b, "bad": bad}


class Sim(threading.Thread):
    """Publishes the observation topics at the sim's rates until stopped."""

    def __init__(self, bus: ZenohBus, camera_hw: tuple[int, int]) -> None:
        super().__init__(daemon=True)
        self.msgs = observation_messages(camera_hw)
        self.pubs = {t.suffix: bus.publisher(t) for t in (*STATE_TOPICS, *m.CAMERAS)}
        self.stop = threading.Event()

    def run(self) -> None:
        clock, cams, n = RateClock(50.0), Schedule(30.0, 50), 0
        while not self.stop.is_set():
            clock.wait()
            sim_ns = n * 20_000_000
            for t in STATE_TOPICS:
                self.pubs[t.suffix].put(self.msgs[t.suffix], sim_ns)
            if cams.is_tick(n):
                for t in m.CAMERAS:
                    self.pubs[t.suffix].put(self.msgs[t.suffix], sim_ns)
            n += 1


class Watch:
    """Drains policy/chunk (send stamps) and policy/status in the caller's thread."""

    def __init__(self, bus: ZenohBus) -> None:
        self.chunks = bus.subscriber(m.POLICY_CHUNK, mode="fifo", depth=4096)
        self.status_in = bus.subscriber(m.POLICY_STATUS, mode="fifo", depth=256)
        self.chunk_ns: list[int] = []
        self.status: m.PolicyStatus | None = None

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.poll()
            time.sleep(0.002)

    def poll(self) -> None:
        while (c := self.chunks.try_recv()) is not None:
            self.chunk_ns.append(c.wall_ns)
        while (s := self.status_in.try_recv()) is not None:
            self.status = s

    def wait_status(self, pred: Any, timeout: float) -> m.PolicyStatus | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.poll()
            if self.status is not None and pred(self.status):
                return self.status
            time.sleep(0.001)
        return None


def _policy_proc(bus: BusConfig, ckpt: Path, threads: int) -> subprocess.Popen[bytes]:
    cfg = {"clock": "realtime", "checkpoint": str(ckpt), "torch_threads": threads,
           "bus": {"rendezvous": bus.rendezvous}}  # fmt: skip
    argv = [sys.executable, "-m", "htd.cli", "run", "services.policy.service:PolicyService",
            "--name", "policy", "--config-json", json.dumps(cfg)]  # fmt: skip
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL)


def run_bench(preset_name: str = "htd", tiny: bool = False, swaps: int = 10,
              settle_s: float = 1.0, camera_hw: tuple[int, int] = (120, 160),
              threads: int = 1, baseline_s: float = 5.0) -> dict[str, Any]:  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="htd-hotswap-"))
    bus_cfg = BusConfig(rendezvous=f"tcp/127.0.0.1:{free_port()}")
    proc = None
    try:
        ck = make_checkpoints(tmp, preset_name, tiny)
        with ZenohBus(bus_cfg) as bus:
            watch = Watch(bus)
            sim = Sim(bus, camera_hw)
            sim.start()
            proc = _policy_proc(bus_cfg, ck["a"], threads)
            if watch.wait_status(lambda s: int(s.swaps) >= 1, 120.0) is None:
                raise RuntimeError("the policy service did not start running checkpoint a")
            watch.pump(2.0)  # warm-up
            watch.chunk_ns.clear()
            watch.pump(baseline_s)  # the same load without swaps, for comparison
            baseline = missed(watch.chunk_ns)
            base_chunks = list(watch.chunk_ns)
            watch.chunk_ns.clear()
            load = bus.publisher(m.POLICY_LOAD)
            order = [ck["b"], ck["bad"], ck["a"]]
            ok_ms, bad_ms, bad_refused = [], [], 0
            request_ns: list[int] = []
            for i in range(swaps):
                path = order[i % 3]
                assert watch.status is not None
                n_swap, n_ref = int(watch.status.swaps), int(watch.status.refused)
                t0 = time.perf_counter()
                request_ns.append(time.time_ns())
                load.put(m.PolicyLoad(path=str(path).encode()), 0)
                s = watch.wait_status(
                    lambda s, a=n_swap, r=n_ref: int(s.swaps) > a or int(s.refused) > r, 60.0
                )
                dt_ms = (time.perf_counter() - t0) * 1e3
                if s is None:
                    raise RuntimeError(f"no answer to load request {i} ({path.name})")
                if int(s.refused) > n_ref:
                    bad_ms.append(dt_ms)
                    bad_refused += path == ck["bad"]
                    if path != ck["bad"]:
                        raise RuntimeError(f"valid checkpoint refused: {text(s.reason)}")
                else:
                    ok_ms.append(dt_ms)
                    if path == ck["bad"]:
                        raise RuntimeError("the corrupt checkpoint was accepted")
                watch.pump(settle_s)
            sim.stop.set()
            sim.join(timeout=5)
            r = _report(watch.chunk_ns, swaps, ok_ms, bad_ms, bad_refused, preset_name, tiny)
            return {**r, **gap_report(watch.chunk_ns, request_ns),
                    "baseline_missed_ticks": baseline[0], "baseline_window_s": baseline[1],
                    "baseline_gap_slots": gap_slots(base_chunks)}  # fmt: skip
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)


def missed(chunk_ns: list[int]) -> tuple[int, float]:
    """(30 Hz ticks without a chunk, window [s]) over the span of the chunks received."""
    if len(chunk_ns) < 2:
        return 0, 0.0
    window_s = (max(chunk_ns) - min(chunk_ns)) / 1e9
    return max(0, round(window_s * 30.0) + 1 - len(chunk_ns)), round(window_s, 2)


def gap_slots(chunk_ns: list[int]) -> int:
    """30 Hz slots inside gaps between consecutive chunks: sum of round(gap * 30) - 1.
    Unlike `missed`, an extra chunk (a swap runs the new model at once) hides no gap."""
    t = np.sort(np.asarray(chunk_ns, np.int64))
    if len(t) < 2:
        return 0
    return int(np.maximum(np.round(np.diff(t) / 1e9 * 30.0) - 1, 0).sum())


def gap_report(chunk_ns: list[int], request_ns: list[int]) -> dict[str, Any]:
    """`gap_slots`, and for every gap of 2+ slots the time from the newest load request
    before it to the gap's start [ms] (a swap's cost shows as gaps soon after requests)."""
    t = np.sort(np.asarray(chunk_ns, np.int64))
    req = np.sort(np.asarray(request_ns, np.int64))
    after = []
    for i in np.flatnonzero(np.diff(t) / 1e9 * 30.0 >= 1.5):
        k = np.searchsorted(req, t[i], side="right") - 1
        after.append(round(float(t[i] - req[k]) / 1e6, 1) if k >= 0 else None)
    return {"gap_slots": gap_slots(chunk_ns), "gaps_ms_after_request": after}


def _report(chunk_ns: list[int], swaps: int, ok_ms: list[float], bad_ms: list[float],
            bad_refused: int, preset_name: str, tiny: bool) -> dict[str, Any]:  # fmt: skip
    t = np.sort(np.asarray(chunk_ns, np.int64))
    n_missed, window_s = missed(chunk_ns)
    gaps = np.diff(t) / 1e6 if len(t) > 1 else np.zeros(1)
    both = ok_ms + bad_ms
    return {
        "swaps": swaps,
        "missed_ticks": n_missed,
        "swap_latency_ms_p50": round(float(np.median(ok_ms)), 1) if ok_ms else None,
        "swap_latency_ms_max": round(float(np.max(ok_ms)), 1) if ok_ms else None,
        "refuse_latency_ms_p50": round(float(np.median(bad_ms)), 1) if bad_ms else None,
        "bad_refused": bad_refused,
        "valid_swapped": len(ok_ms),
        "chunks": len(t),
        "window_s": window_s,
        "chunk_gap_ms_max": round(float(gaps.max()), 1),
        "answer_latency_ms_all": [round(x, 1) for x in both],
        "preset": preset_name + (" (tiny)" if tiny else ""),
        "cpu_count": os.cpu_count(),
    }


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="htd")
    p.add_argument("--tiny", action="store_true", help="the test-sized model")
    p.add_argument("--swaps", type=int, default=10)
    p.add_argument("--settle-s", type=float, default=1.0, help="pause after each swap [s]")
    p.add_argument("--threads", type=int, default=1, help="the service's torch threads")


def bench(a: argparse.Namespace) -> dict[str, Any]:
    return run_bench(a.preset, a.tiny, a.swaps, a.settle_s, threads=a.threads)


def passed(r: dict[str, Any]) -> bool:
    """Exit 0 only when no tick was missed and every corrupt checkpoint was refused."""
    return bool(r["missed_ticks"] == 0 and r["bad_refused"] == (r["swaps"] + 1) // 3)
