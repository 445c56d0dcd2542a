"""The teleop mapping on hand-computed cases, and its inverse used by scripted operators."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.teleop.mapping import (
    MappingConfig,
    OperatorSample,
    Pose,
    body_command,
    calibrate,
    hand_command,
    head_for_torso,
    map_operator,
    wrist_to_operator,
    y_up_to_z_up,
)

YAW90 = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])  # facing +y of V
IDENT = np.array([1.0, 0, 0, 0])
KP = np.zeros((2, 21, 3))


def sample(head: Pose, wrist: Pose, joy=(0.0, 0.0, 0.0)) -> OperatorSample:
    return OperatorSample(head, (wrist, wrist), KP, np.array(joy))


def test_wrist_in_front_of_the_calibrated_head() -> None:
    head = Pose(np.array([1.0, 2.0, 1.6]), YAW90)
    cal = calibrate(head)
    # 0.3 m ahead of the operator (V +y, the heading) and 0.4 m below the head
    wrist = Pose(np.array([1.0, 2.3, 1.2]), YAW90)
    _, w, _ = map_operator(sample(head, wrist), cal, MappingConfig())
    np.testing.assert_allclose(w.pos[0], [0.05 + 0.8 * 0.3, 0.0, 0.45 - 0.8 * 0.4], atol=1e-12)
    np.testing.assert_allclose(w.quat[0], IDENT, atol=1e-12)  # same heading as the head


def test_torso_from_head_pitch_and_height_and_base_from_joystick() -> None:
    head0 = Pose(np.array([0.0, 0.0, 1.6]), IDENT)
    cal = calibrate(head0)
    pitched = Rotation.from_euler("y", 0.2).as_quat(scalar_first=True)
    now = Pose(np.array([0.0, 0.0, 1.5]), pitched)
    b = body_command(sample(now, head0, joy=(1.0, 0.0, -0.5)), cal, MappingConfig())
    np.testing.assert_allclose(b.rpy, [0.0, 0.2, 0.0], atol=1e-12)
    assert float(b.height) == pytest.approx(0.62)
    np.testing.assert_allclose(b.vel, [0.5, 0.0, -0.785], atol=1e-12)


def test_openxr_forward_is_vr_x() -> None:
    p = y_up_to_z_up(Pose(np.array([0.0, 1.7, -0.5]), IDENT))  # 1.7 m up, 0.5 m ahead
    np.testing.assert_allclose(p.pos, [0.5, 0.0, 1.7], atol=1e-12)


def test_inverses_round_trip() -> None:
    cal = calibrate(Pose(np.array([0.3, -0.2, 1.7]), YAW90))
    cfg = MappingConfig(arm_scale=0.9)
    q = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_quat(scalar_first=True)
    w = wrist_to_operator(np.array([0.4, -0.1, 0.2]), q, 1, cal, cfg)
    h = head_for_torso(np.array([0.1, 0.4, -0.3]), 0.65, cal, cfg)
    body, wrist, _ = map_operator(sample(h, w), cal, cfg)
    np.testing.assert_allclose(wrist.pos[1], [0.4, -0.1, 0.2], atol=1e-12)
    assert abs(abs(float(np.dot(wrist.quat[1], q))) - 1) < 1e-12
    np.testing.assert_allclose(body.rpy, [0.1, 0.4, -0.3], atol=1e-12)
    assert float(body.height) == pytest.approx(0.65)


def test_bad_keypoints_are_refused() -> None:
    s = OperatorSample(
        Pose(np.zeros(3), IDENT), (Pose(np.zeros(3), IDENT),) * 2, np.zeros((2, 20, 3)), np.zeros(3)
    )
    with pytest.raises(ValueError, match="keypoints"):
        hand_command(s)
