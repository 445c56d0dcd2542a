"""The paper's tracking metrics: Euler conventions, frames, torso height."""

from __future__ import annotations

import mujoco
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from common import robot
from common.g1.lbc_model import build_lbc_model, set_state
from common.spatial import mat_from_xyz, quat_to_mat, rot_z, torso_rpy, xyz_from_mat
from services.lbc.metrics import Accumulator, step_errors, torso_height


def _quat(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.reshape(-1))
    return q


angle = st.floats(-3.0, 3.0)


@given(angle, st.floats(-1.5, 1.5), angle)
def test_xyz_round_trip(roll: float, pitch: float, yaw: float) -> None:
    r = mat_from_xyz(roll, pitch, yaw)
    assert np.allclose(mat_from_xyz(*xyz_from_mat(r)), r, atol=1e-9)
    assert np.allclose(quat_to_mat(_quat(r)), r, atol=1e-9)


def test_torso_rpy_is_in_the_pelvis_heading_frame() -> None:
    pelvis = rot_z(0.8) @ mat_from_xyz(0.0, 0.3, 0.0)  # pelvis pitch does not enter
    torso = rot_z(0.8) @ mat_from_xyz(0.2, 0.4, -0.3)
    rpy = torso_rpy(_quat(pelvis), _quat(torso))
    assert np.allclose(rpy, (0.2, 0.4, -0.3), atol=1e-9)


def test_step_errors_velocity_in_the_yaw_frame() -> None:
    pelvis = _quat(rot_z(np.pi / 2))
    cmd = np.array([0.3, 0.0, 0.5, 0.72, 0.0, 0.0, 0.0])
    # facing +y and moving along world +y at 0.3 m/s = forward at 0.3 m/s
    e = step_errors(cmd, pelvis, np.array([0.0, 0.3, 0.0]), np.array([0, 0, 0.4]), pelvis, 0.7)
    assert np.isclose(e.E_v, 0.0) and np.isclose(e.E_w, 0.1) and np.isclose(e.E_h, 0.02)
    assert e.E_yaw == e.E_pitch == e.E_roll == 0.0
    acc = Accumulator()
    acc.add(e)
    acc.add(e)
    assert np.isclose(acc.mean()["E_h"], 0.02) and np.isclose(acc.std()["E_h"], 0.0)


def test_torso_height_matches_the_model() -> None:
    lm = build_lbc_model()
    d = mujoco.MjData(lm.model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = np.array(robot.DEFAULT_POSE) + rng.uniform(-0.3, 0.3, robot.N_BODY)
        quat = _quat(mat_from_xyz(*rng.uniform(-0.4, 0.4, 3)))
        set_state(lm, d, q, np.array([0.1, 0.2, 0.7]), quat)
        mujoco.mj_kinematics(lm.model, d)
        assert np.isclose(torso_height(d.qpos[:3], quat, q[12]), d.xpos[lm.torso, 2], atol=1e-6)
