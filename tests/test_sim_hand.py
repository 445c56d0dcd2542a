"""The generated hand: parameters, MJCF kinematics, and the URDF emitted from the same links."""

from __future__ import annotations

from xml.etree import ElementTree as ET

import mujoco
import numpy as np
import pytest

from common import robot
from common.g1.hand import FingerParams, HandParams, hand_tips
from common.g1.hand_mjcf import hand_spec
from common.g1.hand_urdf import hand_urdf


def test_params_validated() -> None:
    with pytest.raises(ValueError, match="4 fingers"):
        HandParams(fingers=(FingerParams((0, 0, 0), (0.04, 0.01, 0.01), (0.03, 0.01, 0.01)),))
    with pytest.raises(ValueError, match="kp"):
        HandParams(kp=0.0)


@pytest.mark.parametrize("side", robot.SIDES)
def test_mjcf_joints_actuators_ranges(side: str) -> None:
    m = hand_spec(side).compile()
    names = [m.joint(i).name for i in range(m.njnt)]
    assert names == [f"{side}_hand_{j}_joint" for j in robot.HAND_JOINTS_ONE]
    assert [m.actuator(i).name for i in range(m.nu)] == [
        f"{side}_hand_{a}" for a in robot.HAND_ACTUATORS
    ]
    np.testing.assert_allclose(m.actuator_ctrlrange, np.array(robot.HAND_ACT_RANGE))
    assert m.neq == len(robot.HAND_COUPLINGS)


def _random_hand_q(rng: np.random.Generator) -> dict[str, float]:
    q: dict[str, float] = {}
    for joint, (lo, hi) in zip(robot.HAND_ACT_JOINTS, robot.HAND_ACT_RANGE, strict=True):
        q[joint] = float(rng.uniform(lo, hi))
    for follower, leader, ratio in robot.HAND_COUPLINGS:
        q[follower] = ratio * q[leader]
    return q


def _mjcf_tips(side: str, q: dict[str, float]) -> np.ndarray:
    m = hand_spec(side).compile()
    d = mujoco.MjData(m)
    for j, v in q.items():
        d.qpos[m.jnt_qposadr[m.joint(f"{side}_hand_{j}_joint").id]] = v
    mujoco.mj_kinematics(m, d)
    return np.array([d.site_xpos[m.site(t.name).id] for t in hand_tips(HandParams(), side)])


@pytest.mark.parametrize("side", robot.SIDES)
def test_urdf_matches_mjcf_structure(side: str) -> None:
    root = ET.fromstring(hand_urdf(side))
    m = hand_spec(side).compile()
    joints = {j.get("name"): j for j in root.iter("joint") if j.get("type") == "revolute"}
    assert set(joints) == {m.joint(i).name for i in range(m.njnt)}
    for name, el in joints.items():
        lim = el.find("limit")
        assert lim is not None
        lo, hi = m.jnt_range[m.joint(name).id]
        assert float(lim.get("lower", "nan")) == pytest.approx(lo, abs=1e-6)
        assert float(lim.get("upper", "nan")) == pytest.approx(hi, abs=1e-6)
    mimics = {j.get("name"): j.find("mimic") for j in joints.values()}
    followers = {n for n, mim in mimics.items() if mim is not None}
    assert followers == {f"{side}_hand_{f}_joint" for f, _, _ in robot.HAND_COUPLINGS}


def test_hands_are_mirror_images() -> None:
    q = _random_hand_q(np.random.default_rng(3))
    left, right = _mjcf_tips("left", q), _mjcf_tips("right", q)
    np.testing.assert_allclose(left * [1, -1, 1], right, atol=1e-9)


@pytest.mark.parametrize("side", robot.SIDES)
def test_urdf_fingertips_match_mjcf(side: str) -> None:
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromXML(hand_urdf(side))
    data = model.createData()
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = _random_hand_q(rng)
        qv = pin.neutral(model)
        for j, v in q.items():
            jid = model.getJointId(f"{side}_hand_{j}_joint")
            qv[model.joints[jid].idx_q] = v
        pin.framesForwardKinematics(model, data, qv)
        tips = hand_tips(HandParams(), side)
        got = np.array([data.oMf[model.getFrameId(t.name)].translation for t in tips])
        np.testing.assert_allclose(got, _mjcf_tips(side, q), atol=1e-7)
