"""`htd eval --in-process`: the in-process lockstep driver's tick order and inputs, the
stack it builds from the eval profile, its options; end to end against the processes."""

from __future__ import annotations

import json
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

from common.clock import Schedule
from common.config import ConfigError
from common.inproc import InProcessDriver
from common.membus import MemBus
from common.messages import JOINTS, TARGET_LOWER, JointState, LowerTarget
from common.service import Service, ServiceConfig, Tick
from htd.eval import EVAL_SEED0, build_eval_profile, eval_main
from htd.eval_inproc import build_stack, split
from tests.conftest import ROOT, htd_cmd

CKPT = ROOT / "training" / "checkpoints" / "insert_t_tiny"


@dataclass(frozen=True)
class NodeConfig(ServiceConfig):
    clock: str = "lockstep"  # type: ignore[assignment]
    sync_hz: float = 0.0  # the producer's rate for a synced input; 0: not synced


class Producer(Service[NodeConfig]):
    """Publishes target/lower with q[0] = the physics step of its tick."""

    def setup(self) -> None:
        self.msg = LowerTarget()

    def step(self, tick: Tick) -> None:
        self.msg.q[0] = tick.step
        self.publish(TARGET_LOWER, self.msg)


class Consumer(Service[NodeConfig]):
    """Records, per tick, the producer step and the sim step it saw."""

    def setup(self) -> None:
        sync = self.cfg.sync_hz or None
        self.lower = self.input(TARGET_LOWER, deadline_s=0.05, sync_hz=sync)
        self.state = self.input(JOINTS, deadline_s=0.05)
        self.seen: dict[int, tuple[int, int]] = {}

    def step(self, tick: Tick) -> None:
        lo, st = self.latest(self.lower).msg, self.latest(self.state).msg
        self.seen[tick.step] = (-1 if lo is None else int(lo.q[0]),
                                -1 if st is None else int(st.q[0]))  # fmt: skip


def run_driver(producer_hz: float, steps: int = 60) -> tuple[dict[str, Consumer], list]:
    """A sim stand-in (state at 50 Hz before the clock, as the sim publishes it), a
    producer, and a synced and an unsynced consumer, ticked in one process."""
    bus = MemBus()
    prod = Producer(NodeConfig(rate_hz=producer_hz), bus, name="producer")
    synced = Consumer(NodeConfig(sync_hz=producer_hz), bus, name="synced")
    free = Consumer(NodeConfig(), bus, name="free")
    # the consumers first in the order: the synced one still must see this step's message
    services: list[Service[NodeConfig]] = [free, prod, synced]
    for s in services:
        s.open(clock=False)
    driver = InProcessDriver(bus, 200, services)
    driver.trace = []
    state, state_pub, sched = JointState(), bus.publisher(JOINTS), Schedule(50.0, 200)
    for step in range(steps):
        if sched.is_tick(step):
            state.q[0] = step
            state_pub.put(state, step * 5_000_000)
        driver.tick(step)
    assert driver.unsynced == {"free": 0, "producer": 0, "synced": 0}
    return {"synced": synced, "free": free}, driver.trace


@pytest.mark.parametrize("producer_hz", [50.0, 30.0])
def test_in_process_ticks_see_what_lockstep_processes_see(producer_hz: float) -> None:
    """A synced input sees its producer's message of the newest tick at or before the step
    (as tests/test_lockstep.py shows across processes), even when its consumer comes
    before the producer in the order; an unsynced one only what was there at the clock:
    from earlier steps, and the sim's state of this step."""
    got, trace = run_driver(producer_hz)
    prod = Schedule(producer_hz, 200)
    due = [s for s in range(60) if s % 4 == 0]
    assert sorted(got["synced"].seen) == sorted(got["free"].seen) == due
    for s in due:
        assert got["synced"].seen[s] == (prod.last_at_or_before(s), s), s
        before = prod.last_at_or_before(s - 1) if s else -1
        assert got["free"].seen[s] == (before, s), s
    # the order of the ticks: the given order, each service on its own schedule
    want = [(s, n) for s in range(60) for n, r in (("free", 50.0), ("producer", producer_hz),
            ("synced", 50.0)) if Schedule(r, 200).is_tick(s)]  # fmt: skip
    assert trace == want


def test_the_stack_is_the_eval_profile_with_the_policy_first(tmp_path: Path) -> None:
    seeds = [EVAL_SEED0 + 3, EVAL_SEED0]
    prof = build_eval_profile("insert_t", str(tmp_path), seeds, overrides=["ik.cmd_deadline_s=0.2"])
    bus = MemBus()
    sim, services = build_stack(prof, bus)
    assert [s.name for s in services] == ["policy", "lbc", "ik", "retarget"]
    assert sim.cfg.seeds == tuple(seeds) and sim.cfg.episodes == 2
    assert sim.cfg.clock == "lockstep" and all(s.cfg.clock == "lockstep" for s in services)
    assert services[2].cfg.cmd_deadline_s == 0.2 and services[2].cfg.cmd_sync_hz == 50.0
    assert services[0].cfg.checkpoint == str(tmp_path.resolve())
    with pytest.raises(ConfigError, match="does not tick"):
        build_stack(build_eval_profile("insert_t", str(tmp_path), seeds, record=str(tmp_path)),
                    bus)  # fmt: skip


def test_jobs_split_the_seeds_into_runs_of_consecutive_seeds() -> None:
    seeds = list(range(EVAL_SEED0, EVAL_SEED0 + 5))
    assert split(seeds, 1) == [seeds]
    assert split(seeds, 2) == [seeds[:3], seeds[3:]]
    assert split(seeds, 9) == [[s] for s in seeds]
    with pytest.raises(ConfigError, match="--jobs"):
        split(seeds, 0)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"jobs": 0, "in_process": True}, "--jobs: 0"),
        ({"jobs": 2}, "--jobs: needs --in-process"),
        ({"in_process": True, "record": "rec"}, "--record"),
    ],
)
def test_eval_options_are_checked(kw: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        eval_main("insert_t", str(CKPT), episodes=1, **kw)


def _eval_json(*extra: str) -> dict:
    r = subprocess.run(htd_cmd("eval", "--checkpoint", str(CKPT), "--json", *extra), cwd=ROOT,
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


def _masked(data: bytes) -> bytes:
    """A message's bytes without its sequence number and wall stamp (header bytes 16-24,
    32-40: docs/wire-format.md)."""
    return data[:16] + data[24:32] + data[40:]


def _recorded(folder: Path) -> dict[str, list[bytes]]:
    """Every bus message of the recordings in `folder`, by key suffix, each once."""
    from mcap.reader import make_reader

    out: dict[str, dict[bytes, bytes]] = {}
    for path in sorted(folder.glob("*.mcap")):
        with path.open("rb") as f:
            for _, ch, msg in make_reader(f).iter_messages():
                if ch.topic.startswith("htd/"):  # not the recorder's foxglove channels
                    out.setdefault(ch.topic.split("/", 2)[2], {})[msg.data[16:24]] = msg.data
    return {k: list(v.values()) for k, v in out.items()}


@pytest.mark.slow
def test_an_in_process_episode_equals_the_processes_one(rendezvous: str, tmp_path: Path) -> None:
    """One seed through the processes (recorded) and in one process: the same episode
    (success, reason, end time, score), and every message the services and the sim sent
    (commands, targets, chunks, state, images, clock, episode events) the same bytes in
    the same order, but for its wall stamp. 92 s here (2-core VM, busy: 1 run)."""
    from htd.eval_inproc import run_stack

    seed = EVAL_SEED0 + 2
    procs = _eval_json("--seeds", str(seed), "--bus", f"rendezvous={rendezvous}",
                       "--record", str(tmp_path))  # fmt: skip
    tap: list[tuple[str, bytes]] = []
    prof = build_eval_profile("insert_t", str(CKPT), [seed])
    results, err = run_stack(prof, [seed], progress=False, tap=tap)
    assert not err
    assert results == procs["per_episode"]
    recorded = _recorded(tmp_path)
    skip = ("status/", "ack/", "policy/status")  # wall-time paced, or only across processes
    topics = [k for k in recorded if not k.startswith(skip)]
    assert {"cmd/body", "target/lower", "policy/chunk", "camera/head_left"} <= set(topics)
    for key in topics:
        rec = recorded[key]
        lo, hi = (int.from_bytes(rec[i][24:32], "little") for i in (0, -1))
        mine = [d for k, d in tap if k == key and lo <= int.from_bytes(d[24:32], "little") <= hi]
        assert [_masked(d) for d in mine] == [_masked(d) for d in rec], key


@pytest.mark.slow
def test_jobs_give_the_runs_of_their_seeds() -> None:
    """--jobs 2 over 3 seeds: the runs [s0, s1] and [s2] on two workers, merged in seed
    order; each equal to the same run on one worker. 40 s here (busy 2-core VM: 1 run)."""
    from htd.eval_inproc import run_stack

    seeds = [EVAL_SEED0, EVAL_SEED0 + 1, EVAL_SEED0 + 2]
    both = _eval_json("--seeds", *map(str, seeds), "--in-process", "--jobs", "2")
    assert [r["seed"] for r in both["per_episode"]] == seeds
    assert [r["episode"] for r in both["per_episode"]] == [0, 1, 2]
    alone, err = run_stack(build_eval_profile("insert_t", str(CKPT), seeds[2:]), seeds[2:],
                           stop=threading.Event(), progress=False)  # fmt: skip
    assert not err
    assert {**both["per_episode"][2], "episode": 0} == alone[0]


def test_in_process_workers_die_with_the_process_that_made_them(tmp_path: Path) -> None:
    """`--jobs N` workers are SIGTERMed when their parent dies, even by SIGKILL, in the
    middle of their work: no orphan evaluation keeps both cores busy."""
    import signal
    import sys
    import time

    script = tmp_path / "pool.py"
    script.write_text(
        "import multiprocessing as mp, os, sys, time\n"
        "from htd.eval_inproc import _die_with_parent\n"
        "def pid(_):\n"
        "    return os.getpid()\n"
        "if __name__ == '__main__':\n"
        "    pool = mp.get_context('spawn').Pool(2, initializer=_die_with_parent,\n"
        "                                        initargs=(os.getpid(),))\n"
        "    pids = sorted(set(pool.map(pid, range(8), chunksize=1)))\n"
        "    pool.map_async(time.sleep, [60, 60], chunksize=1)  # busy, as in an evaluation\n"
        "    time.sleep(0.5)\n"
        "    print(*pids, flush=True)\n"
        "    time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)  # fmt: skip
    assert proc.stdout is not None
    workers = [int(p) for p in proc.stdout.readline().split()]
    assert workers and all(_alive(p) for p in workers)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t_end = time.monotonic() + 10
    while any(_alive(p) for p in workers) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not any(_alive(p) for p in workers)


def _alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, dead but not reaped by init yet, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False
