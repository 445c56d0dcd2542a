"""The paper's training objective as pure functions (Training Paradigm, Eqs. total-tact).

    L = sum_m L_act,m + lambda_F * L_force + lambda_Z * L_tact

Every term is a per-step loss averaged over a chunk: for each sample the mean over its
valid (unpadded) steps, then the mean over the batch, i.e. (1/n) sum_j (1/H_j) sum_l.
A per-step smooth-L1 is the mean over that step's dimensions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .config import (
    ACT_KEYS,
    FUTURE_FORCE,
    FUTURE_TACTILE,
    PAD_MASK,
    PRED_TACTILE_LATENT,
    PRED_TACTILE_TARGET,
)


def masked_chunk_mean(per_step: Tensor, pad_mask: Tensor | None) -> Tensor:
    """(B, H) per-step losses -> scalar; pad_mask (B, H) is True on padding steps.

    A sample whose steps are all padding contributes 0 (and still counts in the batch).
    """
    if pad_mask is None:
        return per_step.mean()
    valid = (~pad_mask).to(per_step.dtype)  # (B, H)
    per_sample = (per_step * valid).sum(1) / valid.sum(1).clamp(min=1.0)  # (B,)
    return per_sample.mean()


def smooth_l1_chunk(
    pred: Tensor, target: Tensor, pad_mask: Tensor | None, beta: float = 1.0
) -> Tensor:
    """Smooth-L1 of a (B, H, ...) chunk: mean over each step's dims, then masked chunk mean."""
    per = F.smooth_l1_loss(pred, target, reduction="none", beta=beta)  # (B, H, ...)
    return masked_chunk_mean(per.flatten(2).mean(-1), pad_mask)


def latent_loss(
    z_hat: Tensor,
    z_star: Tensor,
    pad_mask: Tensor | None,
    beta_mag: float = 1.0,
    beta: float = 1.0,
) -> Tensor:
    """Latent loss on (B, H, R, D): [1 - cos(z_hat, z*)] + beta_mag * smoothL1(|z_hat|, |z*|).

    Computed per region latent (R regions of D dims), averaged over regions, then masked
    chunk mean. z_star must already be a stop-gradient target.
    """
    cos = F.cosine_similarity(z_hat, z_star, dim=-1)  # (B, H, R)
    n_hat, n_star = z_hat.norm(dim=-1), z_star.norm(dim=-1)  # (B, H, R)
    mag = F.smooth_l1_loss(n_hat, n_star, reduction="none", beta=beta)  # (B, H, R)
    per_step = (1.0 - cos + beta_mag * mag).flatten(2).mean(-1)  # (B, H)
    return masked_chunk_mean(per_step, pad_mask)


def total_loss(
    pred: dict[str, Tensor],
    batch: dict[str, Tensor],
    *,
    lambda_force: float = 1.0,
    lambda_tactile: float = 1.0,
    beta_mag: float = 1.0,
    beta: float = 1.0,
) -> tuple[Tensor, dict[str, float]]:
    """The total loss over whichever heads `pred` holds, and each term as a float.

    Raw tactile dreaming (pred has FUTURE_TACTILE) uses smooth-L1 against the raw
    future taxels, weighted by lambda_tactile like the latent loss it replaces.
    """
    mask = batch.get(PAD_MASK)
    terms: dict[str, Tensor] = {
        k: smooth_l1_chunk(pred[k], batch[k], mask, beta) for k in ACT_KEYS if k in pred
    }
    loss = torch.stack(list(terms.values())).sum()
    if FUTURE_FORCE in pred:
        terms["force"] = smooth_l1_chunk(pred[FUTURE_FORCE], batch[FUTURE_FORCE], mask, beta)
        loss = loss + lambda_force * terms["force"]
    if PRED_TACTILE_LATENT in pred:
        z_star = pred[PRED_TACTILE_TARGET].detach()
        terms["tactile"] = latent_loss(pred[PRED_TACTILE_LATENT], z_star, mask, beta_mag, beta)
        loss = loss + lambda_tactile * terms["tactile"]
    elif FUTURE_TACTILE in pred:
        target = batch[FUTURE_TACTILE]
        terms["tactile"] = smooth_l1_chunk(pred[FUTURE_TACTILE], target, mask, beta)
        loss = loss + lambda_tactile * terms["tactile"]
    out = {k: float(v.detach()) for k, v in terms.items()}
    out["loss"] = float(loss.detach())
    return loss, out
