"""The touch-dreaming analysis (`htd train analyze`) on a tiny run's held-out episodes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from common.config import ConfigError, from_dict
from htd.cli import main as htd_main
from training.analysis import dream_analysis, per_step
from training.config import TrainConfig
from training.synthetic_episodes import tiny_model, write_synthetic_dataset
from training.train import train


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One tiny run (2 steps) per preset on 3 synthetic episodes, one held out."""
    tmp = tmp_path_factory.mktemp("runs")
    write_synthetic_dataset(tmp / "data", episodes=3, seconds=2.0, camera_hw=(36, 48))
    return {p: _run(tmp, p) for p in ("htd", "htd_dream_raw", "act")}


def _run(tmp: Path, preset: str) -> Path:
    data = tmp / "data"
    cfg = from_dict(TrainConfig, dict(
        preset=preset, model=tiny_model(), data=str(data), out=str(tmp / preset), steps=2,
        batch_size=4, warmup_steps=1, log_every=1, val_every=2, ckpt_every=2,
        val_fraction=0.34, num_workers=0, progress=False, tensorboard="off", cpu_threads=1,
    ))  # fmt: skip
    return train(cfg)


def test_per_step_means_skip_padding() -> None:
    v = torch.tensor([[1.0, 2.0, 9.0], [3.0, 4.0, 9.0]])
    valid = torch.tensor([[True, True, False], [True, False, False]])
    out = per_step(v, valid)
    assert out[:2] == [2.0, 2.0] and math.isnan(out[2])


@pytest.mark.parametrize(("preset", "keys"), [
    ("htd", {"force_mae", "latent_cosine"}),
    ("htd_dream_raw", {"force_mae", "tactile_mae"}),
])  # fmt: skip
def test_dreamed_against_measured_per_horizon_step(
    runs: dict[str, Path], preset: str, keys: set[str]
) -> None:
    res = dream_analysis(runs[preset], max_samples=64)
    assert res["preset"] == preset and res["val_episodes"] == 1 and res["samples"] > 0
    assert keys <= set(res) and not {"force_mae", "latent_cosine", "tactile_mae"} - keys & set(res)
    for k in keys:
        steps = res[k]
        assert len(steps) == res["horizon"] and all(math.isfinite(x) for x in steps)
        assert min(steps) <= res[f"{k}_mean"] <= max(steps)
    if "latent_cosine" in keys:
        assert all(-1.0 <= c <= 1.0 for c in res["latent_cosine"])


def test_the_cli_prints_json_and_refuses_a_model_without_dreams(
    runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "analyze", "--checkpoint", str(runs["htd"]), "--samples", "16", "--json"]
    assert htd_main(argv) == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 16
    with pytest.raises(ConfigError, match="no dream heads"):
        dream_analysis(runs["act"])
    assert htd_main(["train", "analyze", "--checkpoint", str(tmp_path / "nope")]) == 2
