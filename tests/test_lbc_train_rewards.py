"""Each term of the paper's LBC reward table on hand-made states (training/lbc/rewards.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from common import robot, spatial
from training.lbc import rewards
from training.lbc.rewards import RewardConfig

CFG = RewardConfig()
DEFAULT = np.array(robot.DEFAULT_POSE[robot.LOWER])


def quat_z(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def state(n: int = 1, **over: np.ndarray) -> dict[str, np.ndarray]:
    """A robot standing still at the neutral command, both feet loaded (300 N each)."""
    s = {
        "cmd": np.tile([0.0, 0.0, 0.0, 0.72, 0.0, 0.0, 0.0], (n, 1)),
        "base_pos": np.tile([0.0, 0.0, 0.68], (n, 1)),
        "base_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "base_lin_vel_w": np.zeros((n, 3)),
        "base_ang_vel_b": np.zeros((n, 3)),
        "gravity_b": np.tile([0.0, 0.0, -1.0], (n, 1)),
        "torso_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "torso_height": np.full(n, 0.72),
        "q": np.tile(DEFAULT, (n, 1)),
        "dq": np.zeros((n, 15)),
        "ddq": np.zeros((n, 15)),
        "tau": np.zeros((n, 15)),
        "tau_comp": np.zeros((n, 15)),
        "tau_max": np.tile(robot.BODY_EFFORT_LIMIT[:15], (n, 1)),
        "action": np.zeros((n, 15)),
        "last_action": np.zeros((n, 15)),
        "q_default": DEFAULT,
        "q_soft_min": DEFAULT - 0.5,
        "q_soft_max": DEFAULT + 0.5,
        "contact": np.ones((n, 2), bool),
        "foot_force": np.tile([[0.0, 0.0, 300.0], [0.0, 0.0, 300.0]], (n, 1, 1)),
        "foot_vel": np.zeros((n, 2, 3)),
        "t_contact": np.full((n, 2), 1.0),
        "t_air": np.zeros((n, 2)),
        "foot_pos": np.tile([[0.0, 0.12, 0.03], [0.0, -0.12, 0.03]], (n, 1, 1)),
        "knee_pos": np.tile([[0.0, 0.135, 0.3], [0.0, -0.135, 0.3]], (n, 1, 1)),
        "com": np.tile([0.0, 0.0, 0.6], (n, 1)),
        "nonfoot_force": np.zeros((n, 30)),
        "terminated": np.zeros(n, bool),
    }
    s.update(over)
    return s


def term(name: str, s: dict[str, np.ndarray]) -> np.ndarray:
    return rewards.TERMS[name](s, CFG)


def test_every_paper_term_is_a_function_with_its_weight() -> None:
    assert set(rewards.TERMS) == set(rewards.PAPER_WEIGHTS)
    assert len(rewards.TERMS) == 30
    w = rewards.PAPER_WEIGHTS
    assert (w["torso_pitch"], w["termination"], w["joint_acc"]) == (1.5, -200.0, -2.5e-7)
    with pytest.raises(ValueError, match="unknown terms"):
        RewardConfig(weights={"nope": 1.0})


@pytest.mark.parametrize("name", ["lin_vel", "ang_vel", "height", "torso_roll", "torso_pitch",
                                  "torso_yaw"])  # fmt: skip
def test_tracking_is_max_at_the_command(name: str) -> None:
    cmd = np.array([[0.3, -0.2, 0.5, 0.6, 0.2, 0.4, -0.3]])
    rpy = cmd[0, 4:]
    yaw_p = 0.7  # pelvis heading: tracking is measured in its frame
    r_t = spatial.rot_z(yaw_p) @ spatial.mat_from_xyz(*rpy)
    q_t = _mat_to_quat(r_t)
    v_world = spatial.rot_z(yaw_p) @ np.array([0.3, -0.2, 0.0])
    match = state(cmd=cmd, base_quat=quat_z(yaw_p)[None], torso_quat=q_t[None],
                  base_lin_vel_w=v_world[None], base_ang_vel_b=np.array([[0.0, 0.0, 0.5]]),
                  torso_height=np.array([0.6]))  # fmt: skip
    assert term(name, match)[0] == pytest.approx(1.0, abs=1e-9)
    off = state(cmd=cmd + 0.15, base_quat=quat_z(yaw_p)[None], torso_quat=q_t[None],
                base_lin_vel_w=v_world[None], base_ang_vel_b=np.array([[0.0, 0.0, 0.5]]),
                torso_height=np.array([0.6]))  # fmt: skip
    assert 0.0 < term(name, off)[0] < 1.0


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, r.reshape(-1))
    return q


def test_regularization_terms() -> None:
    s = state()
    for name in ("energy", "action_rate", "joint_acc", "vertical_vel", "roll_pitch_rate"):
        assert term(name, s)[0] == 0.0
    s = state(tau=np.full((1, 15), 2.0), dq=np.full((1, 15), -3.0))
    assert term("energy", s)[0] == pytest.approx(np.sqrt(15) * 6.0)
    s = state(action=np.full((1, 15), 1.0), last_action=np.full((1, 15), 0.5))
    assert term("action_rate", s)[0] == pytest.approx(15 * 0.25)
    assert term("joint_acc", state(ddq=np.full((1, 15), 10.0)))[0] == pytest.approx(1500.0)
    assert term("vertical_vel", state(base_lin_vel_w=np.array([[1.0, 0.0, 0.5]])))[0] == 0.25
    assert term("roll_pitch_rate", state(base_ang_vel_b=np.array([[1.0, 2.0, 5.0]])))[0] == 5.0


TORQUE_GROUPS = [
    ("torque_limit_waist", 12, 0.9),
    ("torque_limit_ankle", 4, 0.99),
    ("torque_limit_hip_pitch", 6, 0.99),
]


@pytest.mark.parametrize(("name", "joint", "frac"), TORQUE_GROUPS)
def test_torque_limit_positive_only_past_the_limit(name: str, joint: int, frac: float) -> None:
    limit = robot.BODY_EFFORT_LIMIT[joint]
    for ratio, positive in ((0.5, False), (frac - 1e-3, False), (frac + 0.05, True), (1.5, True)):
        tau = np.zeros((1, 15))
        tau[0, joint] = -ratio * limit
        r = term(name, state(tau_comp=tau))[0]
        assert (r > 0) == positive
        if positive:
            assert r == pytest.approx(ratio - frac)
    other = np.zeros((1, 15))
    other[0, 3] = 10 * robot.BODY_EFFORT_LIMIT[3]  # the knee is in none of the groups
    assert term(name, state(tau_comp=other))[0] == 0.0


def test_contact_terms() -> None:
    s = state()
    assert term("feet_slide", s)[0] == 0.0  # feet static
    moving = state(foot_vel=np.array([[[0.3, 0.4, 0.0], [0.0, 0.0, 0.2]]]))
    assert term("feet_slide", moving)[0] == pytest.approx(0.5)
    lifted = state(foot_vel=moving["foot_vel"], contact=np.array([[False, True]]))
    assert term("feet_slide", lifted)[0] == 0.0  # a swinging foot may move
    assert term("flying", s)[0] == 0.0
    assert term("flying", state(contact=np.zeros((1, 2), bool)))[0] == 1.0
    assert term("undesired_contacts", s)[0] == 0.0
    nf = np.zeros((1, 30))
    nf[0, [3, 7]] = 50.0
    assert term("undesired_contacts", state(nonfoot_force=nf))[0] == 2.0
    assert term("feet_force", s)[0] == 0.0  # sqrt(300^2 + 300^2) = 424 < 500
    heavy = state(foot_force=np.array([[[0.0, 0.0, 600.0], [0.0, 0.0, 0.0]]]))
    assert term("feet_force", heavy)[0] == pytest.approx(100.0)
    huge = state(foot_force=np.array([[[0.0, 0.0, 5000.0], [0.0, 0.0, 0.0]]]))
    assert term("feet_force", huge)[0] == 400.0
    assert term("feet_stumble", s)[0] == 0.0
    stumble = state(foot_force=np.array([[[200.0, 0.0, 10.0], [0.0, 0.0, 300.0]]]))
    assert term("feet_stumble", stumble)[0] == 1.0


def test_gait_terms_depend_on_standing_or_moving() -> None:
    walk = np.array([[0.4, 0.0, 0.0, 0.72, 0.0, 0.0, 0.0]])
    single: dict[str, Any] = {
        "contact": np.array([[True, False]]),
        "t_contact": np.array([[0.3, 0.0]]),
        "t_air": np.array([[0.0, 0.25]]),
    }
    assert term("feet_air_time", state(cmd=walk, **single))[0] == pytest.approx(0.25)
    assert term("feet_air_time", state(**single))[0] == 0.0  # standing command
    assert term("feet_air_time", state(cmd=walk))[0] == 0.0  # double stance
    assert term("standing_contact", state())[0] == pytest.approx(np.tanh(2.0))
    assert term("standing_contact", state(cmd=walk))[0] == 0.0
    assert term("standing_contact", state(t_contact=np.array([[0.4, 2.0]])))[0] == 0.0


def test_stability_terms() -> None:
    s = state()
    assert term("joint_limits", s)[0] == 0.0
    q = DEFAULT.copy()
    q[3] += 0.7
    assert term("joint_limits", state(q=q[None]))[0] == pytest.approx(0.2)
    assert term("flat_orientation", s)[0] == 0.0
    g = np.array([[0.3, 0.4, -np.sqrt(0.75)]])
    assert term("flat_orientation", state(gravity_b=g))[0] == pytest.approx(0.25)
    assert term("feet_distance", s)[0] == 0.0
    close = state(foot_pos=np.array([[[0.0, 0.05, 0.03], [0.0, -0.05, 0.03]]]))
    assert term("feet_distance", close)[0] == pytest.approx(0.1)
    assert term("center_of_gravity", s)[0] == pytest.approx(1.0)
    off = state(com=np.array([[0.2, 0.0, 0.6]]))
    assert term("center_of_gravity", off)[0] == pytest.approx(np.exp(-1.0))
    assert term("knee_width", s)[0] == pytest.approx(1.0)
    narrow = state(knee_pos=np.array([[[0.0, 0.085, 0.3], [0.0, -0.085, 0.3]]]))
    assert term("knee_width", narrow)[0] == pytest.approx(np.exp(-1.0))


def test_joint_deviation_groups() -> None:
    for name in ("joint_deviation_hip", "joint_deviation_waist", "joint_deviation_legs"):
        assert term(name, state())[0] == 0.0
    q = DEFAULT.copy()
    q[[1, 2, 7, 8]] += 0.1  # hip roll, hip yaw
    assert term("joint_deviation_hip", state(q=q[None]))[0] == pytest.approx(0.4)
    assert term("joint_deviation_legs", state(q=q[None]))[0] == pytest.approx(0.0)
    q = DEFAULT.copy()
    q[12:15] -= 0.2
    assert term("joint_deviation_waist", state(q=q[None]))[0] == pytest.approx(0.6)


def test_termination_and_total() -> None:
    s = state(n=2, terminated=np.array([False, True]))
    assert term("termination", s).tolist() == [0.0, 1.0]
    total, parts = rewards.compute(s, CFG)
    assert set(parts) == set(rewards.PAPER_WEIGHTS)
    assert total[0] - total[1] == pytest.approx(200.0 * CFG.dt)
    np.testing.assert_allclose(total, np.sum(list(parts.values()), axis=0))


def test_batched_rotations_match_the_metrics_module() -> None:
    rng = np.random.default_rng(0)
    qp, qt = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    qp /= np.linalg.norm(qp, axis=1, keepdims=True)
    qt /= np.linalg.norm(qt, axis=1, keepdims=True)
    got = spatial.torso_rpy(qp, qt)
    want = np.array([spatial.torso_rpy(a, b) for a, b in zip(qp, qt, strict=True)])
    np.testing.assert_allclose(got, want, atol=1e-9)
