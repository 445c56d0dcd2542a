"""IK and retarget as processes in lockstep with the sim (pelvis pinned): wrist targets
on the bus move the simulated palms there; hand keypoints close the hand."""

from __future__ import annotations

import subprocess

import mujoco
import numpy as np
import pytest

from common import messages as m
from common import robot
from common.bus import BusConfig, ZenohBus
from services.ik.model import build_ik_model
from tests.conftest import ROOT, htd_cmd, wait_for

# in front of the table edge (x 0.22 m): a hand sent over it from below catches under it
TARGET = np.array([[0.17, 0.22, 0.12], [0.17, -0.20, 0.15]])
PALM_IN = np.array([[np.sqrt(0.5), np.sqrt(0.5), 0, 0], [np.sqrt(0.5), -np.sqrt(0.5), 0, 0]])


def palms(ik, q_body: np.ndarray) -> np.ndarray:
    data = mujoco.MjData(ik.model)
    data.qpos[ik.body_qpos] = q_body
    mujoco.mj_kinematics(ik.model, data)
    return np.array([data.xpos[b] for b in ik.wrist_body])


PROFILE = """
clock = "lockstep"
[bus]
rendezvous = "{rdv}"
[[service]]
name = "sim"
kind = "sim"
[service.config]
fixed_base = true
cameras = []
required = {{ ik = 50.0, retarget = 50.0, commander = 50.0 }}
[[service]]
name = "ik"
kind = "ik"
after = ["sim"]
[service.config]
cmd_sync_hz = 50.0
joints_sync_hz = 50.0
[[service]]
name = "retarget"
kind = "retarget"
after = ["sim"]
[service.config]
cmd_sync_hz = 50.0
[[service]]
name = "commander"
kind = "tests.nodes:Commander"
after = ["ik", "retarget"]
[service.config]
wrist_pos = {pos}
wrist_quat = {quat}
hands = ["fist", "open"]
"""


@pytest.mark.slow  # ~15 s; test_sim_service keeps the lockstep sim across processes
def test_wrist_and_hand_commands_move_the_sim(procs, rendezvous, tmp_path) -> None:
    """The shipped arms-lockstep profile plus a lockstep commander, all as processes."""
    path = tmp_path / "arms.toml"
    path.write_text(PROFILE.format(rdv=rendezvous, pos=TARGET.tolist(), quat=PALM_IN.tolist()))
    sup = subprocess.Popen(htd_cmd("up", str(path)), cwd=ROOT)
    procs.append(sup)
    ik = build_ik_model()
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        joints = bus.subscriber(m.JOINTS)
        first = wait_for(lambda: joints.try_recv(), timeout=90)
        assert first is not None
        last = wait_for(
            lambda: (j := joints.try_recv()) and j.sim_ns > first.sim_ns + 4e9 and j, timeout=120
        )
        assert last is not None, "4 s of sim time"
        q = np.asarray(last.q)
    sup.terminate()
    assert sup.wait(timeout=30) == 0
    err = np.linalg.norm(palms(ik, q[: robot.N_BODY]) - TARGET, axis=1)
    assert np.all(err < 0.03), f"palm errors {err} m"
    hands = q[robot.N_BODY :].reshape(2, robot.N_HAND_JOINTS)
    assert hands[0, 4] > 0.6, "left fist: middle finger curled"
    assert hands[1, 4] < 0.3, "right open: middle finger straight"
