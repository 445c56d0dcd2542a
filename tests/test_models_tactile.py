"""The per-region tactile encoder."""

import pytest

torch = pytest.importorskip("torch")

from common.robot import N_TAXELS, TACTILE_PATCHES, TACTILE_REGIONS  # noqa: E402
from training.models.tactile import TactileEncoder  # noqa: E402


@pytest.fixture(scope="module")
def enc():
    torch.manual_seed(0)
    return TactileEncoder(latent_dim=8, channels=4, pool=2).eval()


def test_region_embedding_shape(enc):
    assert enc(torch.rand(N_TAXELS)).shape == (6, 8)
    assert enc(torch.rand(3, 2, N_TAXELS)).shape == (3, 2, 6, 8)


def test_small_patches_get_one_conv_large_two(enc):
    for g in enc.groups:
        n_conv = sum(isinstance(m, torch.nn.Conv2d) for m in g.cnn)
        assert n_conv == (1 if g.rows * g.cols <= 16 else 2)
    assert sum(g.n for g in enc.groups) == len(TACTILE_PATCHES) == 17


@pytest.mark.parametrize("patch", TACTILE_PATCHES, ids=lambda p: f"{p.region}-{p.name}")
def test_one_patch_changes_only_its_region(enc, patch):
    x = torch.rand(2, N_TAXELS)
    y = x.clone()
    y[:, patch.start : patch.stop] = torch.rand(2, patch.size)
    with torch.no_grad():
        diff = (enc(x) - enc(y)).abs().amax(dim=(0, 2))  # (6,)
    r = TACTILE_REGIONS.index(patch.region)
    assert diff[r] > 0
    assert torch.all(diff[torch.arange(6) != r] == 0)


def test_patch_grid_is_row_major(enc):
    # the group's gather reproduces the row-major (rows, cols) grid of each patch
    x = torch.arange(N_TAXELS, dtype=torch.float32)[None]
    for g in enc.groups:
        grid = x[:, g.index].view(1, g.n, g.rows, g.cols)
        first = int(g.index[0, 0])
        assert grid[0, 0, 0, 1] == first + 1 and grid[0, 0, 1, 0] == first + g.cols


def test_per_patch_branches_equal_the_grouped_convolution() -> None:
    """The fast path (one ungrouped conv per patch on slices of the grouped weights) gives
    the grouped convolution's outputs and weight gradients."""
    torch.manual_seed(1)
    enc = TactileEncoder(latent_dim=8, channels=4, pool=2)
    fast = [g for g in enc.groups if g.per_patch]
    assert fast, "no group takes the per-patch path"
    x = torch.rand(5, N_TAXELS)
    for g in fast:
        patches = x[:, g.index].view(5, g.n, g.rows, g.cols)
        ref = g.cnn(patches)
        grads_ref = torch.autograd.grad(ref.square().sum(), list(g.cnn.parameters()))
        out = g._branches(patches)
        grads = torch.autograd.grad(out.square().sum(), list(g.cnn.parameters()))
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        for a, b in zip(grads, grads_ref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
