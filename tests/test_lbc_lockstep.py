"""The shipped `lbc-lockstep` profile as processes: sim (free base, empty floor), the LBC
(model backend) and the exerciser's random torso commands and arm motion in lockstep over
Zenoh; the robot stays up and its torso follows each command."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from common import messages as m
from common import robot
from common.bus import BusConfig, ZenohBus
from common.spatial import mat_from_xyz, torso_rpy
from tests.conftest import ROOT, htd_cmd, wait_for

SEGMENT_S = 4.0  # the profile's resample_s
SIM_S = 3 * SEGMENT_S


@pytest.mark.slow  # ~14 s; test_sim_service keeps the lockstep sim across processes
def test_lbc_keeps_the_robot_up_under_random_commands_in_lockstep(procs, rendezvous, tmp_path):  # type: ignore[no-untyped-def]
    text = (ROOT / "htd" / "profiles" / "lbc-lockstep.toml").read_text()
    path = tmp_path / "lbc.toml"
    path.write_text(text + f'\n[bus]\nrendezvous = "{rendezvous}"\n')
    sup = subprocess.Popen(htd_cmd("up", str(path)), cwd=ROOT)
    procs.append(sup)
    samples: list[tuple[float, float, tuple[float, float, float]]] = []  # t, pelvis z, rpy
    cmds: dict[int, np.ndarray] = {}  # segment -> commanded roll, pitch, yaw
    episodes, arms = [], []
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        base = bus.subscriber(m.BASE, mode="fifo")
        cmd = bus.subscriber(m.CMD_BODY, mode="fifo")
        upper = bus.subscriber(m.TARGET_UPPER)
        ep = bus.subscriber(m.EPISODE, mode="fifo")
        status = bus.subscriber(m.status_topic("sim"))

        def until_done() -> bool:
            while (c := cmd.try_recv()) is not None:
                cmds.setdefault(int(c.sim_ns / 1e9 // SEGMENT_S), np.asarray(c.rpy).copy())
            if (u := upper.try_recv()) is not None:
                arms.append(np.asarray(u.q).copy())
            while (e := ep.try_recv()) is not None:
                episodes.append((int(e.event), e.reason))
            while (b := base.try_recv()) is not None:
                rpy = torso_rpy(np.asarray(b.quat), np.asarray(b.torso_quat))
                samples.append((b.sim_ns / 1e9, float(b.pos[2]), rpy))
                if b.sim_ns > SIM_S * 1e9:
                    return True
            return False

        assert wait_for(until_done, timeout=200), f"{SIM_S} s of sim time"
        last = wait_for(lambda: status.try_recv(), timeout=5)
    sup.terminate()
    assert sup.wait(timeout=30) == 0
    assert not [e for e in episodes if e[0] == 1], f"no episode ended (a fall would): {episodes}"
    assert min(z for _, z, _ in samples) > robot.FALLEN_HEIGHT + 0.1
    assert last is not None and b"missing=" not in bytes(last.detail), "lockstep kept"
    assert np.ptp(np.array(arms), axis=0).max() > 0.2, "the arms moved"
    assert len(cmds) >= 3 and len({tuple(np.round(c, 6)) for c in cmds.values()}) >= 3
    for seg in range(3):  # the torso settles on each command: last second of each segment
        want = mat_from_xyz(*cmds[seg])
        lo, hi = (seg + 0.75) * SEGMENT_S, (seg + 1) * SEGMENT_S
        # the angle between commanded and measured torso orientation (Euler roll and yaw are
        # degenerate near pitch 1.4, one of these commands)
        err = [np.arccos(np.clip((np.trace(want.T @ mat_from_xyz(*r)) - 1) / 2, -1, 1))
               for t, _, r in samples if lo <= t < hi]  # fmt: skip
        # within 0.15 rad plus 10 % of the commanded rotation from upright (pitch 1.4 with a
        # roll and yaw is a ~1.6 rad rotation the backend tracks to ~0.2 rad)
        bound = 0.15 + 0.1 * np.arccos(np.clip((np.trace(want) - 1) / 2, -1, 1))
        assert np.mean(err) < bound, f"segment {seg}: command {cmds[seg]}, error {np.mean(err)}"
