"""The processor shared by the dataset and the policy: rotations, actions, normalization."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common import messages as m
from training.models import preset
from training.processor import (
    action_features,
    build_observation,
    compute_stats,
    matrix_to_quat,
    model_spec,
    quat_to_rot6d,
    resize_image,
    rot6d_to_matrix,
    step_to_commands,
    unnormalize_actions,
)

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_rot6d_round_trip(values: list[float]) -> None:
    q = np.asarray(values) / np.linalg.norm(values)
    back = matrix_to_quat(rot6d_to_matrix(quat_to_rot6d(q)))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9  # q and -q: same rotation
    R = rot6d_to_matrix(quat_to_rot6d(q))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_actions_invert_to_the_commands() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    body = m.BodyCommand(vel=[0.1, -0.2, 0.3], rpy=[0.1, 0.2, -0.3], height=0.65)
    wrist = m.WristCommand(pos=rng.normal(size=(2, 3)), quat=q)
    hand = m.HandCommand(keypoints=rng.normal(size=(2, 21, 3)))
    act = action_features(body, wrist, hand)
    assert {k: v.shape for k, v in act.items()} == {
        "act_wrist": (18,),
        "act_torso": (4,),
        "act_base": (3,),
        "act_hand": (126,),
    }
    b, w, h = step_to_commands(act)
    assert np.allclose(b.vel, body.vel, atol=1e-6) and np.isclose(b.height, 0.65)
    assert np.allclose(w.pos, wrist.pos, atol=1e-6) and np.allclose(w.quat, q, atol=1e-5)
    assert np.allclose(h.keypoints, hand.keypoints, atol=1e-6)


def test_unnormalize_inverts_the_stats() -> None:
    x = np.random.default_rng(1).normal(3.0, 2.0, size=(100, 3))
    stats = compute_stats({"act_base": [x]})
    z = (torch.tensor(x, dtype=torch.float32) - torch.tensor(stats["act_base"]["mean"])) / (
        torch.tensor(stats["act_base"]["std"])
    )
    back = unnormalize_actions({"act_base": z.float()}, stats)["act_base"]
    assert torch.allclose(back, torch.tensor(x, dtype=torch.float32), atol=1e-5)


def test_build_observation_needs_every_input_and_names_the_missing_one() -> None:
    cfg = preset("htd", image_hw=(32, 32))
    latest: dict[str, m.Message] = {"state/joints": m.JointState()}
    with pytest.raises(KeyError, match="state/base"):
        build_observation(latest, {}, cfg)


def test_resize_keeps_uint8_and_identity_at_the_same_size() -> None:
    rgb = np.random.default_rng(2).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    assert np.array_equal(resize_image(rgb, (48, 64)), rgb.transpose(2, 0, 1))
    small = resize_image(rgb, (24, 32))
    assert small.shape == (3, 24, 32) and small.dtype == np.uint8


def test_spec_lists_inputs_and_actions() -> None:
    spec = model_spec(preset("htd_no_touch_td", horizon=10), 30.0)
    assert "tactile" not in spec["inputs"] and spec["actions"]["act_hand"] == [10, 126]
    assert spec["chunk_dt_ns"] == 33_333_333 and "cmd/wrist" in spec["commands"]
