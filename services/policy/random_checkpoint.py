"""Checkpoints and observations made up for the hot-swap bench and the tests.

`random_checkpoint` writes a real checkpoint (save_checkpoint, the trainer's extra: stats,
spec, step) of a freshly initialized model: it runs, it is just untrained.
`observation_messages` gives one plausible message per observation topic.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common import messages as m
from common.robot import N_BODY, N_HAND_ACT, N_JOINTS, N_TAXELS
from common.wire import Message
from training.models import HTD, ModelConfig, save_checkpoint
from training.processor import STAT_KEYS, model_spec

RATE_HZ = 30.0


def unit_stats(config: ModelConfig) -> dict[str, dict[str, list[float]]]:
    """Mean 0, std 1 for every normalized key (so normalization is the identity)."""
    dims = {"proprio_body": config.dim_body, "proprio_hand": config.dim_hand,
            "hand_force": config.dim_force, **config.action_dims}  # fmt: skip
    return {k: {"mean": [0.0] * dims[k], "std": [1.0] * dims[k]} for k in STAT_KEYS}


def random_checkpoint(
    directory: str | os.PathLike[str],
    config: ModelConfig,
    seed: int = 0,
    step: int = 0,
    stats: dict[str, Any] | None = None,
) -> Path:
    torch.manual_seed(seed)
    model = HTD(config).eval()
    extra = {
        "stats": stats or unit_stats(config),
        "spec": model_spec(config, RATE_HZ),
        "step": step,
        "provenance": {"synthetic": True, "seed": seed},
    }
    return save_checkpoint(directory, model, config, extra)


def observation_messages(
    camera_hw: tuple[int, int] = (48, 64), seed: int = 0, sim_ns: int = 0
) -> dict[str, Message]:
    """One message of every observation topic, keyed by suffix, stamped sim_ns."""
    rng = np.random.default_rng(seed)
    q = np.zeros(N_JOINTS)
    q[:N_BODY] = rng.uniform(-0.3, 0.3, N_BODY)
    q[N_BODY:] = rng.uniform(0.0, 1.0, N_JOINTS - N_BODY)
    out: dict[str, Message] = {
        m.JOINTS.suffix: m.JointState(q=q, dq=np.zeros(N_JOINTS), tau=np.zeros(N_JOINTS)),
        m.BASE.suffix: m.BaseState(
            quat=[1.0, 0, 0, 0], gravity=[0, 0, -1.0], torso_quat=[1.0, 0, 0, 0]
        ),  # fmt: skip
    }
    for t in m.CAMERAS:
        out[t.suffix] = m.Image(rgb=rng.integers(0, 256, (*camera_hw, 3), dtype=np.uint8))
    for t in (m.TACTILE_LEFT, m.TACTILE_RIGHT):
        out[t.suffix] = m.Tactile(counts=rng.integers(0, 4096, N_TAXELS).astype(np.uint16))
    for t in (m.HAND_FORCE_LEFT, m.HAND_FORCE_RIGHT):
        out[t.suffix] = m.HandForce(force=rng.uniform(0, 2, N_HAND_ACT))
    for msg in out.values():
        msg.sim_ns = sim_ns
    return out
