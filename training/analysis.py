"""The paper's touch-dreaming analysis on held-out episodes.

For a checkpoint with dream heads, over the validation episodes of the run that made it
(the same split: the run's data, `val_fraction` and seed from the checkpoint's `train`
config, its normalization statistics):

- future hand forces: the mean absolute error of the dreamed forces against the measured
  ones, per horizon step (normalized units: each of the 12 force dims divided by its
  training std), padding steps excluded;
- latent tactile (`dream_tactile = "latent"`): the cosine similarity of the dreamed region
  latents against the EMA teacher's latents of the measured future tactile frames, per
  horizon step (mean over hands x regions);
- raw tactile (`dream_tactile = "raw"`): the mean absolute error of the dreamed taxels
  against the measured ones (in [0, 1]), per horizon step.

    htd train analyze --checkpoint runs/htd/selected [--data DIR] [--json]
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from common.config import ConfigError, from_dict

from .config import TrainConfig
from .dataset import ChunkDataset, split_episodes
from .models.checkpoint import load_checkpoint
from .models.config import (
    FUTURE_FORCE,
    FUTURE_TACTILE,
    PAD_MASK,
    PRED_TACTILE_LATENT,
    PRED_TACTILE_TARGET,
)


def held_out(extra: dict[str, Any], data: str | None) -> tuple[TrainConfig, list[Any]]:
    """The run's config (data replaced by `data` if given) and its validation episodes."""
    from .train import load_episodes

    train = dict(extra.get("train") or {})
    if not train:
        raise ConfigError("checkpoint has no training config (extra.train): cannot split")
    if data is not None:
        train["data"] = data
    cfg = from_dict(TrainConfig, train)
    _, val = split_episodes(load_episodes(cfg, 0), cfg.val_fraction, cfg.seed)
    return cfg, val


def per_step(values: Tensor, valid: Tensor) -> list[float]:
    """Mean over the batch of (B, H) `values` where `valid`, per horizon step (NaN where a
    step has no valid sample)."""
    n = valid.sum(0).clamp(min=1)
    out = (values * valid).sum(0) / n
    out[valid.sum(0) == 0] = float("nan")
    return [round(float(v), 6) for v in out]


@torch.no_grad()
def dream_analysis(checkpoint: str | os.PathLike[str], data: str | None = None,
                   max_samples: int = 2048, batch_size: int = 32) -> dict[str, Any]:  # fmt: skip
    """The figures of the module docstring for one checkpoint, as a JSON-able dict."""
    model, mcfg, extra = load_checkpoint(checkpoint)
    preset = (extra.get("train") or {}).get("preset", "?")
    if not mcfg.dreams:
        raise ConfigError(f"{checkpoint}: preset {preset!r} has no dream heads")
    cfg, val = held_out(extra, data)
    if not val:
        raise ConfigError(f"{checkpoint}: its run held out no episode (val_fraction, files)")
    ds = ChunkDataset(val, extra["stats"], mcfg)
    # a fixed, evenly spread subset of the held-out samples
    idx = torch.linspace(0, len(ds) - 1, min(max_samples, len(ds))).long().unique()
    sums: dict[str, list[Tensor]] = {}
    for chunk in idx.split(batch_size):
        items = [ds[int(i)] for i in chunk]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        pred, _, _ = model(batch)
        valid = ~batch[PAD_MASK]  # (B, H)
        if FUTURE_FORCE in pred:
            err = (pred[FUTURE_FORCE] - batch[FUTURE_FORCE]).abs().mean(-1)  # (B, H)
            sums.setdefault("force_mae", []).append(torch.stack([err, valid.float()]))
        if PRED_TACTILE_LATENT in pred:
            cos = torch.nn.functional.cosine_similarity(
                pred[PRED_TACTILE_LATENT], pred[PRED_TACTILE_TARGET], dim=-1
            ).mean(-1)  # (B, H): over hands x regions
            sums.setdefault("latent_cosine", []).append(torch.stack([cos, valid.float()]))
        if FUTURE_TACTILE in pred:
            err = (pred[FUTURE_TACTILE] - batch[FUTURE_TACTILE]).abs().mean((-1, -2))  # (B, H)
            sums.setdefault("tactile_mae", []).append(torch.stack([err, valid.float()]))
    out: dict[str, Any] = {
        "checkpoint": str(Path(checkpoint)),
        "preset": preset,
        "horizon": mcfg.horizon,
        "val_episodes": len(val),
        "samples": len(idx),
    }
    for name, parts in sums.items():
        vals, valid = torch.cat(parts, dim=1)  # each (B_total, H)
        steps = per_step(vals, valid.bool())
        out[name] = steps
        out[f"{name}_mean"] = round(float((vals * valid).sum() / valid.sum().clamp(min=1)), 6)
    return out
