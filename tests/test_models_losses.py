"""The loss formulas on hand-computed tensors."""

import math

import pytest

torch = pytest.importorskip("torch")

from training.models.losses import (  # noqa: E402
    latent_loss,
    masked_chunk_mean,
    smooth_l1_chunk,
    total_loss,
)


def test_smooth_l1_chunk_masked_average():
    # B=2, H=3, D=2; sample 0 has its last step padded, sample 1 none.
    pred = torch.zeros(2, 3, 2)
    target = torch.tensor(
        [
            [[0.5, 0.0], [2.0, 0.0], [100.0, 100.0]],  # step losses: 0.0625, 0.75, (pad)
            [[1.0, 1.0], [0.0, 0.0], [0.0, 3.0]],  # step losses: 0.5, 0, 1.25
        ]
    )
    pad = torch.tensor([[False, False, True], [False, False, False]])
    # smooth-L1 (beta=1): 0.5 x^2 for |x| < 1 else |x| - 0.5; mean over D per step
    s0 = (0.125 / 2 + 1.5 / 2) / 2  # mean over 2 valid steps
    s1 = (0.5 + 0.0 + 1.25) / 3
    expect = (s0 + s1) / 2
    assert smooth_l1_chunk(pred, target, pad).item() == pytest.approx(expect, rel=1e-6)
    # no mask: plain mean over everything
    full = smooth_l1_chunk(pred, target, None).item()
    assert full == pytest.approx((0.0625 + 0.75 + 99.5 + 0.5 + 0 + 1.25) / 6, rel=1e-6)


def test_smooth_l1_beta_and_all_padded_sample():
    pred, target = torch.zeros(1, 1, 1), torch.full((1, 1, 1), 0.5)
    assert smooth_l1_chunk(pred, target, None, beta=0.25).item() == pytest.approx(0.375)
    per = torch.tensor([[1.0, 2.0], [5.0, 7.0]])
    pad = torch.tensor([[True, True], [False, True]])
    assert masked_chunk_mean(per, pad).item() == pytest.approx((0.0 + 5.0) / 2)


def test_latent_loss_known_vectors():
    # one region per step; H=2
    z_hat = torch.tensor([[[[1.0, 0.0]], [[3.0, 4.0]]]])  # (B=1, H=2, R=1, D=2)
    z_star = torch.tensor([[[[0.0, 2.0]], [[6.0, 8.0]]]])
    # step 0: cos = 0 -> 1; norms 1 vs 2 -> smoothL1(1) = 0.5
    # step 1: cos = 1 -> 0; norms 5 vs 10 -> 4.5
    beta_mag = 0.1
    expect = ((1.0 + beta_mag * 0.5) + (0.0 + beta_mag * 4.5)) / 2
    assert latent_loss(z_hat, z_star, None, beta_mag).item() == pytest.approx(expect, rel=1e-6)
    pad = torch.tensor([[False, True]])
    assert latent_loss(z_hat, z_star, pad, beta_mag).item() == pytest.approx(1.05, rel=1e-6)


def test_latent_loss_averages_regions():
    z_hat = torch.tensor([[[[1.0, 0.0], [1.0, 1.0]]]])  # (1, 1, R=2, 2)
    z_star = torch.tensor([[[[-1.0, 0.0], [2.0, 2.0]]]])
    # region 0: 1 - (-1) = 2, norms equal; region 1: cos 1, norms sqrt2 vs 2sqrt2
    mag = math.sqrt(2) - 0.5
    assert latent_loss(z_hat, z_star, None, 1.0).item() == pytest.approx((2.0 + mag) / 2)


def test_total_loss_weights_terms():
    B, H = 1, 2
    pred = {
        "act_wrist": torch.zeros(B, H, 3),
        "act_base": torch.zeros(B, H, 1),
        "future_force": torch.zeros(B, H, 2),
        "future_tactile_latent": torch.tensor([[[[1.0, 0.0]], [[1.0, 0.0]]]]),
        "future_tactile_latent_target": torch.tensor([[[[0.0, 1.0]], [[0.0, 1.0]]]]),
    }
    batch = {
        "act_wrist": torch.full((B, H, 3), 0.5),  # 0.125
        "act_base": torch.full((B, H, 1), 2.0),  # 1.5
        "future_force": torch.full((B, H, 2), 3.0),  # 2.5
    }
    loss, terms = total_loss(pred, batch, lambda_force=0.1, lambda_tactile=2.0, beta_mag=0.5)
    assert terms["act_wrist"] == pytest.approx(0.125)
    assert terms["act_base"] == pytest.approx(1.5)
    assert terms["force"] == pytest.approx(2.5)
    assert terms["tactile"] == pytest.approx(1.0)
    assert loss.item() == pytest.approx(0.125 + 1.5 + 0.1 * 2.5 + 2.0 * 1.0)
    assert terms["loss"] == pytest.approx(loss.item())
