"""The processor shared by training and the policy service: bus messages <-> model tensors.

Two steps, both used by the dataset (on MCAP-decoded messages) and by the policy (on live
bus messages), so the two can never disagree:

1. `obs_features(latest, config)` / `action_features(body, wrist, hand)`: raw per-frame
   numpy features (images resized to the model's size and kept uint8, tactile kept as
   uint16 counts, low-dim vectors in float32, physical units).
2. `normalize_obs(features, stats, config)`: tensors in the model's batch format
   (images /255, tactile /4095, low-dim keys standardized with the training statistics).

`build_observation(latest, stats, config)` is the two in one. Action chunks predicted by the
model are in normalized units; `unnormalize_actions` and `chunk_to_commands` undo that.

Layouts (per frame), all documented in docs/training.md:
- proprio_body (35) = 29 body joint positions [rad], projected gravity (3), base angular
  velocity (3, body frame) [rad/s]. proprio_hand (24) = the hand joint positions [rad].
- hand_force (12) = left then right HandForce.force. tactile (2, 1062) = left, right counts.
- act_wrist (18) = per wrist (left, right): position xyz [m], then the 6D rotation = the first
  two columns of the rotation matrix (r00, r10, r20, r01, r11, r21). act_torso (4) =
  roll, pitch, yaw, height. act_base (3) = vx, vy, wz. act_hand (126) = keypoints (2, 21, 3).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from common import messages as m
from common.g1.cameras import CAMERA_TOPICS
from common.robot import N_BODY, TACTILE_MAX
from common.wire import Message
from training.models.config import (
    ACT_KEYS,
    FUTURE_FORCE,
    OBS_HAND_FORCE,
    OBS_PROPRIO_BODY,
    OBS_PROPRIO_HAND,
    OBS_TACTILE,
    TAXELS,
    ModelConfig,
)

#: Low-dim keys that get mean/std statistics. future_force uses hand_force's.
STAT_KEYS: Final = (OBS_PROPRIO_BODY, OBS_PROPRIO_HAND, OBS_HAND_FORCE, *ACT_KEYS)
STD_FLOOR: Final = 1e-3  # a dimension constant over the training data is only centred

Stats = dict[str, dict[str, list[float]]]  # key -> {"mean": [...], "std": [...]}


def obs_topics(config: ModelConfig) -> tuple[m.Topic, ...]:
    """The bus topics an observation for `config` needs."""
    topics = [m.JOINTS, m.BASE, *(CAMERA_TOPICS[c] for c in config.cameras)]
    if config.touch_inputs or config.dreams:
        topics += [m.TACTILE_LEFT, m.TACTILE_RIGHT, m.HAND_FORCE_LEFT, m.HAND_FORCE_RIGHT]
    return tuple(topics)


ACTION_TOPICS: Final = (m.CMD_BODY, m.CMD_WRIST, m.CMD_HAND)


# -- rotations --------------------------------------------------------------------------


def quat_to_rot6d(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions w x y z (any norm) -> (..., 6) first two matrix columns."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    col0 = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    col1 = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)
    return np.concatenate([col0, col1], axis=-1)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019); tolerates unnormalized input."""
    a, b = r6[..., :3], r6[..., 3:]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions w x y z with w >= 0
    (Shepperd: each row below is 4 q_i q; use the one with the largest q_i)."""
    R = np.asarray(R, dtype=np.float64)
    r = lambda i, j: R[..., i, j]  # noqa: E731
    d = np.stack(
        [
            1 + r(0, 0) + r(1, 1) + r(2, 2),
            1 + r(0, 0) - r(1, 1) - r(2, 2),
            1 - r(0, 0) + r(1, 1) - r(2, 2),
            1 - r(0, 0) - r(1, 1) + r(2, 2),
        ],
        axis=-1,
    )
    rows = np.stack(
        [
            np.stack([d[..., 0], r(2, 1) - r(1, 2), r(0, 2) - r(2, 0), r(1, 0) - r(0, 1)], -1),
            np.stack([r(2, 1) - r(1, 2), d[..., 1], r(0, 1) + r(1, 0), r(0, 2) + r(2, 0)], -1),
            np.stack([r(0, 2) - r(2, 0), r(0, 1) + r(1, 0), d[..., 2], r(1, 2) + r(2, 1)], -1),
            np.stack([r(1, 0) - r(0, 1), r(0, 2) + r(2, 0), r(1, 2) + r(2, 1), d[..., 3]], -1),
        ],
        axis=-2,
    )  # (..., 4, 4)
    best = np.argmax(d, axis=-1)[..., None, None]
    q = np.take_along_axis(rows, best, axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


# -- step 1: raw features ---------------------------------------------------------------


def resize_image(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, h, w) uint8, bilinear with antialiasing (identity if same size)."""
    if rgb.shape[:2] == tuple(hw):
        return np.ascontiguousarray(rgb.transpose(2, 0, 1))
    x = torch.from_numpy(np.array(rgb)).permute(2, 0, 1)[None].float()
    y = F.interpolate(x, size=hw, mode="bilinear", antialias=True, align_corners=False)
    return y[0].add_(0.5).clamp_(0, 255).to(torch.uint8).numpy()  # round half up


def _need(latest: Mapping[str, Message], topic: m.Topic) -> Any:
    msg = latest.get(topic.suffix)
    if msg is None:
        raise KeyError(f"no {topic.suffix} message yet; an observation needs it")
    if not isinstance(msg, topic.type):
        raise TypeError(f"{topic.suffix}: got {type(msg).__name__}, expected {topic.type.__name__}")
    return msg


def obs_features(latest: Mapping[str, Message], config: ModelConfig) -> dict[str, np.ndarray]:
    """Raw per-frame observation features from the newest message of each topic."""
    joints: m.JointState = _need(latest, m.JOINTS)
    base: m.BaseState = _need(latest, m.BASE)
    out: dict[str, np.ndarray] = {
        OBS_PROPRIO_BODY: np.concatenate([joints.q[:N_BODY], base.gravity, base.ang_vel]),
        OBS_PROPRIO_HAND: np.asarray(joints.q[N_BODY:]),
    }
    for cam in config.cameras:
        img: m.Image = _need(latest, CAMERA_TOPICS[cam])
        out[cam] = resize_image(img.rgb, config.image_hw)
    touch = (m.HAND_FORCE_LEFT, m.HAND_FORCE_RIGHT, m.TACTILE_LEFT, m.TACTILE_RIGHT)
    if config.touch_inputs or config.dreams or all(t.suffix in latest for t in touch):
        fl: m.HandForce = _need(latest, m.HAND_FORCE_LEFT)
        fr: m.HandForce = _need(latest, m.HAND_FORCE_RIGHT)
        tl: m.Tactile = _need(latest, m.TACTILE_LEFT)
        tr: m.Tactile = _need(latest, m.TACTILE_RIGHT)
        out[OBS_HAND_FORCE] = np.concatenate([fl.force, fr.force])
        out[OBS_TACTILE] = np.stack([tl.counts, tr.counts])  # (2, 1062) uint16
    return {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in out.items()}


def action_features(
    body: m.BodyCommand, wrist: m.WristCommand, hand: m.HandCommand
) -> dict[str, np.ndarray]:
    """The commanded action at one time, as the model's four action vectors (float32)."""
    r6 = quat_to_rot6d(wrist.quat)  # (2, 6)
    act_wrist = np.concatenate([wrist.pos, r6], axis=-1).reshape(-1)  # (18,)
    out = {
        "act_wrist": act_wrist,
        "act_torso": np.concatenate([body.rpy, [body.height]]),
        "act_base": np.asarray(body.vel),
        "act_hand": np.asarray(hand.keypoints).reshape(-1),
    }
    return {k: v.astype(np.float32) for k, v in out.items()}


# -- statistics and step 2 --------------------------------------------------------------


def compute_stats(arrays: Mapping[str, list[np.ndarray]]) -> Stats:
    """Mean and std per dimension of each low-dim key over all frames given (float64 sums)."""
    stats: Stats = {}
    for key in STAT_KEYS:
        if key not in arrays or not arrays[key]:
            continue
        x = np.concatenate([np.asarray(a, np.float64) for a in arrays[key]], axis=0)
        mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), STD_FLOOR)
        stats[key] = {"mean": mean.tolist(), "std": std.tolist()}
    return stats


def _standardize(x: Tensor, s: Mapping[str, list[float]]) -> Tensor:
    mean = torch.tensor(s["mean"], dtype=torch.float32)
    std = torch.tensor(s["std"], dtype=torch.float32)
    return (x - mean) / std


def normalize_obs(
    features: Mapping[str, np.ndarray], stats: Stats, config: ModelConfig
) -> dict[str, Tensor]:
    """Raw features of one frame (or a stack of frames) -> model tensors, unbatched."""
    out: dict[str, Tensor] = {}
    for cam in config.cameras:
        out[cam] = torch.from_numpy(np.array(features[cam])).float().div_(255.0)
    for key in (OBS_PROPRIO_BODY, OBS_PROPRIO_HAND, OBS_HAND_FORCE):
        if key in features and (key != OBS_HAND_FORCE or config.touch_inputs):
            out[key] = _standardize(torch.from_numpy(np.array(features[key])), stats[key])
    if config.touch_inputs and OBS_TACTILE in features:
        out[OBS_TACTILE] = tactile_to_unit(features[OBS_TACTILE])
    return out


def tactile_to_unit(counts: np.ndarray) -> Tensor:
    """Raw counts 0..4095 -> float in [0, 1] (values above the ceiling are clipped)."""
    x = torch.from_numpy(np.array(counts, dtype=np.float32))
    return x.div_(float(TACTILE_MAX)).clamp_(0.0, 1.0)


def normalize_targets(features: Mapping[str, np.ndarray], stats: Stats) -> dict[str, Tensor]:
    """Action chunks (H, dim) and future forces (H, 12) in normalized units."""
    out = {k: _standardize(torch.from_numpy(np.array(features[k])), stats[k]) for k in ACT_KEYS}
    if FUTURE_FORCE in features:
        ff = torch.from_numpy(np.array(features[FUTURE_FORCE]))
        out[FUTURE_FORCE] = _standardize(ff, stats[OBS_HAND_FORCE])
    return out


def build_observation(
    latest: Mapping[str, Message], stats: Stats, config: ModelConfig
) -> dict[str, Tensor]:
    """Model inputs (unbatched: add a batch dim with v[None]) from the newest bus messages,
    keyed by topic suffix. The dataset uses exactly these two steps."""
    return normalize_obs(obs_features(latest, config), stats, config)


def unnormalize_actions(pred: Mapping[str, Tensor], stats: Stats) -> dict[str, Tensor]:
    """Model output chunks (..., H, dim) -> physical units, for the action keys present."""
    out = {}
    for k in ACT_KEYS:
        if k in pred:
            mean = torch.tensor(stats[k]["mean"], dtype=pred[k].dtype, device=pred[k].device)
            std = torch.tensor(stats[k]["std"], dtype=pred[k].dtype, device=pred[k].device)
            out[k] = pred[k] * std + mean
    return out


def step_to_commands(
    step: Mapping[str, np.ndarray],
) -> tuple[m.BodyCommand, m.WristCommand, m.HandCommand]:
    """One unnormalized chunk step {act_*: (dim,)} -> the three command messages."""
    w = np.asarray(step["act_wrist"], np.float64).reshape(2, 9)
    torso = np.asarray(step["act_torso"], np.float64)
    body = m.BodyCommand(vel=step["act_base"], rpy=torso[:3], height=torso[3])
    wrist = m.WristCommand(pos=w[:, :3], quat=matrix_to_quat(rot6d_to_matrix(w[:, 3:])))
    hand = m.HandCommand(keypoints=np.asarray(step["act_hand"]).reshape(2, m.N_KEYPOINTS, 3))
    return body, wrist, hand


def model_spec(config: ModelConfig, rate_hz: float) -> dict[str, Any]:
    """The observation/action spec stored in a checkpoint, for the policy to validate against."""
    H = config.horizon
    inputs: dict[str, list[int]] = {c: [3, *config.image_hw] for c in config.cameras}
    inputs[OBS_PROPRIO_BODY] = [config.dim_body]
    inputs[OBS_PROPRIO_HAND] = [config.dim_hand]
    if config.touch_inputs:
        inputs[OBS_HAND_FORCE] = [config.dim_force]
        inputs[OBS_TACTILE] = [2, TAXELS]
    return {
        "format": "htd-spec/1",
        "rate_hz": rate_hz,
        "chunk_dt_ns": round(1e9 / rate_hz),
        "horizon": H,
        "topics": [t.suffix for t in obs_topics(config)],
        "commands": [t.suffix for t in ACTION_TOPICS],
        "inputs": inputs,
        "actions": {k: [H, d] for k, d in config.action_dims.items()},
        "normalized": [*STAT_KEYS, "images /255", "tactile /4095"],
        "layout": {
            OBS_PROPRIO_BODY: "q[0:29] (common.robot order), base gravity (3), base ang_vel (3)",
            OBS_PROPRIO_HAND: "q[29:53]",
            OBS_HAND_FORCE: "left force (6), right force (6)",
            "act_wrist": "per wrist (left, right): pos xyz, rot6d = R[:, 0], R[:, 1]",
            "act_torso": "roll, pitch, yaw, height",
            "act_base": "vx, vy, wz",
            "act_hand": "keypoints (2, 21, 3) flattened",
        },
    }
