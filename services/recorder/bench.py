"""Recorder benchmark: another process publishes a robot's load, this one records it.

    htd bench recorder --json [--duration 10] [--out DIR]

Load (per second): 4 cameras 160x120 RGB at 30 Hz (random pixels: the worst case for
compression), both hands' tactile (1062 taxels) and hand forces at 50 Hz, joint and base
state at 50 Hz, body/wrist/hand commands and lower/upper/hand targets at 50 Hz, inside one
episode (start and stop events). Prints {"messages", "gaps", "lost", "bad", "mb_per_s",
"write_ms_p99", ...}: lost = sent minus recorded (the publisher reports what it sent).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from common import messages as m
from common.bus import BusConfig, ZenohBus
from common.net import free_port
from common.robot import N_TAXELS

TOKEN = "recorder-bench"


def _load(h: int, w: int) -> list[tuple[m.Topic, float, list[m.Message]]]:
    """(topic, rate [Hz], messages to cycle through) for every stream of the load. The
    frames cycle through 64 random images (3.7 MB at 160x120): more than a chunk holds,
    so compression sees no repeats."""
    rng = np.random.default_rng(0)
    pool: list[m.Message] = [
        m.Image(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for _ in range(64)
    ]
    streams: list[tuple[m.Topic, float, list[m.Message]]] = [
        (cam, 30.0, pool[i::4]) for i, cam in enumerate(m.CAMERAS)
    ]
    counts = rng.integers(0, 4096, N_TAXELS).astype(np.uint16)
    fifty: list[tuple[m.Topic, m.Message]] = [
        (m.TACTILE_LEFT, m.Tactile(counts=counts)),
        (m.TACTILE_RIGHT, m.Tactile(counts=counts)),
        (m.HAND_FORCE_LEFT, m.HandForce()),
        (m.HAND_FORCE_RIGHT, m.HandForce()),
        (m.JOINTS, m.JointState()),
        (m.BASE, m.BaseState()),
        (m.CMD_BODY, m.BodyCommand(height=0.72)),
        (m.CMD_WRIST, m.WristCommand()),
        (m.CMD_HAND, m.HandCommand()),
        (m.TARGET_LOWER, m.LowerTarget()),
        (m.TARGET_UPPER, m.UpperTarget()),
        (m.TARGET_HAND, m.HandTarget()),
    ]
    return streams + [(t, 50.0, [msg]) for t, msg in fifty]


def publish_load(bus_cfg: BusConfig, duration: float, h: int = 120, w: int = 160) -> dict[str, int]:
    """Wait for the recorder's token, publish one episode of load; return sent per suffix."""
    with ZenohBus(bus_cfg) as bus:
        deadline = time.monotonic() + 30
        while TOKEN not in bus.alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)  # let the subscription reach us
        streams = _load(h, w)
        pubs = {t.suffix: bus.publisher(t) for t, _, _ in streams}
        episode = bus.publisher(m.EPISODE)
        ev = m.EpisodeEvent(event=0, task=b"bench", seed=0, episode=0)
        episode.put(ev, 0)
        sent = dict.fromkeys(pubs, 0)
        t0 = time.perf_counter()
        nxt = [t0] * len(streams)
        while (now := time.perf_counter()) < t0 + duration:
            for i, (topic, rate, msgs) in enumerate(streams):
                if now >= nxt[i]:
                    n = sent[topic.suffix]
                    pubs[topic.suffix].put(msgs[n % len(msgs)], sim_ns=int(n * 1e9 / rate))
                    sent[topic.suffix] = n + 1
                    nxt[i] += 1.0 / rate
            time.sleep(max(0.0, min(nxt) - time.perf_counter()))
        ev.event[...] = 1
        ev.reason[...] = b"done"
        episode.put(ev, int(duration * 1e9))
        sent["episode"] = 2
        time.sleep(0.5)
    return sent


def run(duration: float, out: Path) -> dict[str, Any]:
    from .recorder import Recorder
    from .service import RecorderConfig, drain

    bus_cfg = BusConfig(rendezvous=f"tcp/127.0.0.1:{free_port()}")
    cfg = RecorderConfig(bus=bus_cfg, out_dir=str(out))
    rec = Recorder(cfg)
    with ZenohBus(bus_cfg) as bus:
        sub = bus.raw_subscriber(cfg.key_expr(), cfg.depth, remote_only=True)
        bus.declare_token(TOKEN)
        argv = [sys.executable, "-m", "services.recorder.bench", bus_cfg.rendezvous, str(duration)]
        pub = subprocess.Popen(argv, stdout=subprocess.PIPE)
        cpu0 = _cpu_s()
        while pub.poll() is None:
            if drain(sub, rec) == 0:
                time.sleep(cfg.idle_sleep_s)
            rec.tick()
        cpu = _cpu_s() - cpu0
        drain(sub, rec, budget_s=2.0)
        rec.close()
    out_text = pub.stdout.read() if pub.stdout else b""
    sent: dict[str, int] = json.loads(out_text) if pub.returncode == 0 else {}
    s = rec.session
    recorded = {k.removeprefix(rec.prefix): v.received for k, v in s.keys.items()}
    lost = sum(max(0, n - recorded.get(k, 0)) for k, n in sent.items())
    size = sum(p.stat().st_size for p in rec.files)
    ms = np.asarray(rec.write_ms)
    return {
        "messages": s.received,
        "sent": sum(sent.values()),
        "gaps": s.gaps,
        "lost": lost,
        "bad": s.bad,
        "mb_per_s": round(s.bytes / duration / 1e6, 2),
        "file_mb": round(size / 1e6, 2),
        "write_ms_p50": round(float(np.percentile(ms, 50)), 3) if ms.size else None,
        "write_ms_p99": round(float(np.percentile(ms, 99)), 3) if ms.size else None,
        "write_ms_max": round(float(ms.max()), 3) if ms.size else None,
        "recorder_cpu_pct": round(100 * cpu / duration, 1),
        "files": [str(p) for p in rec.files],
        "error": rec.error,
    }


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=10.0, help="publishing time [s]")
    p.add_argument("--out", default=None, help="keep the recording here (default: a temp dir)")


def bench(args: argparse.Namespace) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        return run(args.duration, Path(args.out or tmp))


def passed(result: dict[str, Any]) -> bool:
    """Exit 0 only when nothing was lost and no write failed."""
    return result["error"] is None and result["lost"] == 0


if __name__ == "__main__":  # the publisher `run` starts: python -m ... RENDEZVOUS DURATION
    print(json.dumps(publish_load(BusConfig(rendezvous=sys.argv[1]), float(sys.argv[2]))))
