"""Per-region tactile encoder (paper, "Per-Finger/Region Tactile Encoder").

One hand's 1062 taxels -> 6 region embeddings (pinky, ring, middle, index, thumb, palm).
Every patch of common.robot.TACTILE_PATCHES is reshaped to its row-major grid and runs
through its own small CNN: one conv layer for small patches (3x3 tips), two for the large
ones. Patches of the same grid shape are batched as one grouped convolution (groups = one
per patch), which keeps their weights separate and their outputs independent; for the
two-layer groups the forward pass over many frames (the EMA teacher's H future frames of
every sample) runs each patch's branch as its own ungrouped convolution on slices of the
same weights (`per_patch`, from PER_PATCH_MIN frames): the same numbers, 2.4-2.6x faster
on CPU than oneDNN's grouped convolution at 960 frames, slower at a few frames.
Each patch
is pooled to pool x pool, the patches of a region are flattened and concatenated, and a
per-region MLP maps them to a latent_dim embedding. Both hands share the encoder.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from common.robot import N_TAXELS, TACTILE_PATCHES, TACTILE_REGIONS, Patch

from .layers import MLP

#: Patches with at most this many taxels get the one-layer CNN branch.
SMALL_PATCH: int = 16
#: From this many hand frames on, two-layer groups run one patch branch at a time.
PER_PATCH_MIN: int = 64


class PatchGroup(nn.Module):
    """All patches with one grid shape, each through its own CNN branch."""

    index: Tensor  # (n, rows*cols) flat taxel indices, row-major per patch

    def __init__(self, patches: Sequence[Patch], channels: int, pool: int) -> None:
        super().__init__()
        n, rows, cols = len(patches), patches[0].rows, patches[0].cols
        assert all((p.rows, p.cols) == (rows, cols) for p in patches)
        self.n, self.rows, self.cols = n, rows, cols
        self.out_dim = channels * pool * pool  # per patch
        index = torch.stack([torch.arange(p.start, p.stop) for p in patches])  # (n, r*c)
        self.register_buffer("index", index, persistent=False)
        c = n * channels
        layers: list[nn.Module] = [nn.Conv2d(n, c, 3, padding=1, groups=n), nn.GELU()]
        if rows * cols > SMALL_PATCH:
            layers += [nn.Conv2d(c, c, 3, padding=1, groups=n), nn.GELU()]
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(pool))
        # grouped convolutions are slow on CPU (oneDNN) on many frames; one branch at a time
        # is not (measured: 2.4-2.6x faster at 960 frames, slower below ~64: PER_PATCH_MIN)
        self.per_patch = n > 1 and rows * cols > SMALL_PATCH

    def forward(self, x: Tensor) -> Tensor:
        N = x.shape[0]
        g = x[:, self.index].view(N, self.n, self.rows, self.cols)  # (N, n, rows, cols)
        fast = self.per_patch and N >= PER_PATCH_MIN
        y = self._branches(g) if fast else self.cnn(g)  # (N, n*C, pool, pool)
        return y.view(N, self.n, self.out_dim)  # (N, n, C*pool*pool)

    def _branches(self, g: Tensor) -> Tensor:
        """self.cnn(g), one patch's branch at a time: patch k's output channels of each
        grouped conv are its weight rows [k*C, (k+1)*C)."""
        convs = [m for m in self.cnn if isinstance(m, nn.Conv2d)]
        outs = []
        for k in range(self.n):
            h = g[:, k : k + 1]  # (N, 1, rows, cols)
            for conv in convs:
                c, bias = conv.out_channels // self.n, conv.bias
                assert bias is not None  # built with bias=True above
                w, b = conv.weight[k * c : (k + 1) * c], bias[k * c : (k + 1) * c]
                h = F.gelu(F.conv2d(h, w, b, padding=1))  # (N, C, rows, cols)
            outs.append(self.cnn[-1](h))  # (N, C, pool, pool)
        return torch.cat(outs, dim=1)


class TactileEncoder(nn.Module):
    """(..., 1062) taxels of one hand in [0, 1] -> (..., 6, latent_dim) region embeddings."""

    def __init__(self, latent_dim: int, channels: int, pool: int) -> None:
        super().__init__()
        shapes = sorted({(p.rows, p.cols) for p in TACTILE_PATCHES})
        self.groups = nn.ModuleList(
            PatchGroup([p for p in TACTILE_PATCHES if (p.rows, p.cols) == s], channels, pool)
            for s in shapes
        )
        # where each patch's features land: (group, position in group), in layout order
        where = {}
        for gi, s in enumerate(shapes):
            same = [p for p in TACTILE_PATCHES if (p.rows, p.cols) == s]
            where.update({(p.region, p.name): (gi, k) for k, p in enumerate(same)})
        self.region_patches = [
            [where[(p.region, p.name)] for p in TACTILE_PATCHES if p.region == r]
            for r in TACTILE_REGIONS
        ]
        d_patch = channels * pool * pool
        self.region_mlps = nn.ModuleList(
            MLP(len(ps) * d_patch, 2 * latent_dim, latent_dim) for ps in self.region_patches
        )
        self.latent_dim = latent_dim

    def forward(self, tactile: Tensor) -> Tensor:
        lead = tactile.shape[:-1]
        assert tactile.shape[-1] == N_TAXELS, f"expected {N_TAXELS} taxels, got {tactile.shape}"
        x = tactile.reshape(-1, N_TAXELS)  # (N, 1062)
        feats = [g(x) for g in self.groups]  # each (N, n_g, C*pool*pool)
        regions = []
        for mlp, patches in zip(self.region_mlps, self.region_patches, strict=True):
            f = torch.cat([feats[gi][:, k] for gi, k in patches], dim=-1)  # (N, n_p*C*p*p)
            regions.append(mlp(f))  # (N, latent)
        z = torch.stack(regions, dim=1)  # (N, 6, latent)
        return z.view(*lead, len(TACTILE_REGIONS), self.latent_dim)  # (..., 6, latent)
