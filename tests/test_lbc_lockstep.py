"""The shipped `lbc-lockstep` profile as processes: sim (free base, empty floor), the LBC
(model backend) and the exerciser's random torso commands and arm motion in lockstep over
Zenoh; the robot stays up."""

from __future__ import annotations

import subprocess

import numpy as np

from common import messages as m
from common import robot
from common.bus import BusConfig, ZenohBus
from services.lbc.metrics import torso_rpy
from tests.conftest import ROOT, htd_cmd, wait_for

SIM_S = 12.0  # three commands of 4 s


def test_lbc_keeps_the_robot_up_under_random_commands_in_lockstep(procs, rendezvous, tmp_path):  # type: ignore[no-untyped-def]
    text = (ROOT / "htd" / "profiles" / "lbc-lockstep.toml").read_text()
    path = tmp_path / "lbc.toml"
    path.write_text(text + f'\n[bus]\nrendezvous = "{rendezvous}"\n')
    sup = subprocess.Popen(htd_cmd("up", str(path)), cwd=ROOT)
    procs.append(sup)
    heights, pitches, cmds, episodes = [], [], [], []
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        base = bus.subscriber(m.BASE, mode="fifo")
        cmd = bus.subscriber(m.CMD_BODY)
        ep = bus.subscriber(m.EPISODE, mode="fifo")

        def until_done() -> bool:
            while (b := base.try_recv()) is not None:
                heights.append(float(b.pos[2]))
                pitches.append(torso_rpy(np.asarray(b.quat), np.asarray(b.torso_quat))[1])
                if b.sim_ns > SIM_S * 1e9:
                    return True
            if (c := cmd.try_recv()) is not None:
                cmds.append(np.asarray(c.rpy).copy())
            while (e := ep.try_recv()) is not None:
                episodes.append((int(e.event), e.reason))
            return False

        assert wait_for(until_done, timeout=240), f"{SIM_S} s of sim time"
    sup.terminate()
    assert sup.wait(timeout=30) == 0
    assert len({tuple(np.round(c, 6)) for c in cmds}) >= 3, "the torso command changed"
    assert not [e for e in episodes if e[0] == 1], f"no episode ended (a fall would): {episodes}"
    assert min(heights) > robot.FALLEN_HEIGHT + 0.1, "the pelvis stayed well above the fall rule"
    assert np.ptp(pitches) > 0.2, "the torso pitched with the commands"
