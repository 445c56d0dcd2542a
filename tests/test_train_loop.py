"""The training loop on a tiny model and a tiny synthetic dataset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from common.config import ConfigError, from_dict
from htd.cli import main as htd_main
from htd.cli import parse_args
from training.cli import train_config
from training.config import TrainConfig
from training.dataset import ChunkDataset
from training.episodes import Episode, load_episode
from training.models import load_checkpoint
from training.synthetic_episodes import tiny_model, write_synthetic_dataset, write_synthetic_episode
from training.train import load_episodes, lr_factor, provenance, random_shift, train, wanted


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("episodes")
    write_synthetic_dataset(folder, episodes=3, seconds=2.0, camera_hw=(36, 48))
    return folder


def _cfg(data: Path, out: Path, **kw: object) -> TrainConfig:
    base = dict(
        preset="htd",
        model={**tiny_model(), "dropout": 0.1},
        data=str(data),
        out=str(out),
        steps=8,
        batch_size=8,
        lr=1e-3,
        warmup_steps=2,
        log_every=1,
        val_every=4,
        ckpt_every=4,
        keep_last=0,
        num_workers=0,
        progress=False,
        tensorboard="off",
        cpu_threads=1,  # on a shared 2-core machine, 2 threads per process run ~10x slower
    )
    return from_dict(TrainConfig, {**base, **kw})


def _metrics(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_loss_decreases(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    train(_cfg(data, out, steps=40, val_every=20, ckpt_every=40, model=tiny_model()))
    losses = [r["loss"] for r in _metrics(out) if "loss" in r]
    assert len(losses) == 40
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.6 * first, (first, last)
    val = [r["val_loss"] for r in _metrics(out) if "val_loss" in r]
    assert len(val) == 2 and all(v == v for v in val)
    rows = [r for r in _metrics(out) if "data_wait_frac" in r]
    assert all(0 <= r["data_wait_frac"] < 1 for r in rows)


def test_checkpoint_loads_into_the_policy_path_with_identical_outputs(
    data: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    train(_cfg(data, out, steps=4))
    model, mcfg, extra = load_checkpoint(out / "latest")
    assert extra["step"] == 4 and extra["provenance"]["step"] == 4
    files = extra["provenance"]["files"]
    assert len(files) == 3 and all(len(f["sha256"]) == 64 for f in files)
    assert {f["split"] for f in files} == {"train", "val"}
    assert extra["train"]["preset"] == "htd" and extra["spec"]["horizon"] == mcfg.horizon
    ep = load_episode(sorted(data.glob("*.mcap"))[0], mcfg)
    ds = ChunkDataset([ep], extra["stats"], mcfg)
    obs = {k: v[None] for k, v in ds[5].items() if k in model.input_keys}
    again, _, _ = load_checkpoint(out / "step_0000004")
    a, b = model.act(obs), again.act(obs)
    assert a.keys() == b.keys() == set(mcfg.action_dims)
    for k in a:
        assert torch.equal(a[k], b[k])
    # the saved weights are exactly the loaded ones, teacher included
    weights = load_file(out / "latest" / "model.safetensors")
    assert any(k.startswith("teacher.") for k in weights)
    for k, v in model.state_dict().items():
        assert torch.equal(v, weights[k]), k


def test_resume_continues_identically(data: Path, tmp_path: Path) -> None:
    """2N steps in one go == N steps, a fresh process state, then N more from the checkpoint
    (dropout on, so the RNG state must be restored too)."""
    full = tmp_path / "full"
    train(_cfg(data, full, steps=8))
    resumed = tmp_path / "resumed"
    train(_cfg(data, resumed, steps=8, resume=str(full / "step_0000004")))
    torch.manual_seed(12345)  # the resumed run must not depend on the RNG it started with
    a = load_file(full / "step_0000008" / "model.safetensors")
    b = load_file(resumed / "step_0000008" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la = [r["loss"] for r in _metrics(full) if "loss" in r][4:]
    lb = [r["loss"] for r in _metrics(resumed) if "loss" in r]
    assert la == lb
    o_a = load_file(full / "step_0000008" / "optimizer.safetensors")
    o_b = load_file(resumed / "step_0000008" / "optimizer.safetensors")
    assert all(torch.equal(o_a[k], o_b[k]) for k in o_a)


def test_resume_latest_and_keep_last(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    train(_cfg(data, out, steps=4, ckpt_every=2, keep_last=1, preset="act"))
    assert sorted(p.name for p in out.glob("step_*")) == ["step_0000004"]
    assert (out / "latest").resolve().name == "step_0000004"
    train(_cfg(data, out, steps=6, ckpt_every=2, keep_last=2, preset="act", resume="latest"))
    assert sorted(p.name for p in out.glob("step_*")) == ["step_0000004", "step_0000006"]
    with pytest.raises(ValueError, match="model config differs"):
        train(_cfg(data, out, steps=8, preset="htd", resume="latest"))


def test_random_shift_moves_each_image_within_the_pad() -> None:
    """Every image is its padded self cropped at an offset in [0, 2 pad], drawn per image;
    the same seed draws the same shifts (a resumed run), other keys are left alone."""
    torch.manual_seed(0)
    imgs = torch.rand(6, 3, 12, 16)
    batch = {"cam": imgs.clone(), "proprio": torch.zeros(6, 4)}
    random_shift(batch, ("cam",), 2, seed=7)
    padded = torch.nn.functional.pad(imgs, (2, 2, 2, 2), mode="replicate")
    offsets = []
    for i in range(6):
        crops = {(y, x): padded[i, :, y : y + 12, x : x + 16] for y in range(5) for x in range(5)}
        hits = [off for off, crop in crops.items() if torch.equal(batch["cam"][i], crop)]
        assert len(hits) == 1, i
        offsets.append(hits[0])
    assert len(set(offsets)) > 1  # not one shift for the whole batch
    again = {"cam": imgs.clone()}
    random_shift(again, ("cam",), 2, seed=7)
    assert torch.equal(again["cam"], batch["cam"])
    assert torch.equal(batch["proprio"], torch.zeros(6, 4))


def test_training_with_random_shift_runs_and_resumes_identically(
    data: Path, tmp_path: Path
) -> None:
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    train(_cfg(data, full, steps=8, augment_shift=3))
    train(_cfg(data, resumed, steps=8, augment_shift=3, resume=str(full / "step_0000004")))
    a = load_file(full / "step_0000008" / "model.safetensors")
    b = load_file(resumed / "step_0000008" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    plain = load_file(train(_cfg(data, tmp_path / "plain", steps=8)) / "model.safetensors")
    assert any(not torch.equal(a[k], plain[k]) for k in a)  # the shifts changed training


def test_lr_schedule_warms_up_then_decays() -> None:
    cfg = TrainConfig(steps=100, warmup_steps=10, min_lr_ratio=0.1)
    f = [lr_factor(s, cfg) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[9:], f[10:], strict=False)) and f[99] > 0.1


def test_config_is_strict() -> None:
    with pytest.raises(ConfigError, match="unknown key bogus"):
        from_dict(TrainConfig, {"bogus": 1})
    with pytest.raises(ConfigError, match="preset"):
        TrainConfig(preset="nope")
    with pytest.raises(ConfigError, match="unknown ModelConfig keys"):
        TrainConfig(model={"horizont": 3})
    cfg = train_config(
        parse_args(["train", "--preset", "act", "--data", "d", "--out", "o", "--set",
                    "model.horizon=12"])
    )  # fmt: skip
    assert cfg.model_config().horizon == 12 and cfg.preset == "act"
    assert htd_main(["train", "--data", "d", "--out", "o", "--set", "lr=fast"]) == 2
    assert htd_main(["train", "--data", "d"]) == 2


def test_episode_filter_reads_the_recorder_metadata(tmp_path: Path) -> None:
    def ep(**episode: str) -> Episode:
        return Episode("f", "0" * 64, tmp_path, {"metadata": {"episode": episode}})

    good, failed = ep(complete="true", success="true"), ep(complete="true", success="false")
    broken = ep(complete="false", success="false")
    assert [wanted(e, "complete") for e in (good, failed, broken)] == [True, True, False]
    assert [wanted(e, "success") for e in (good, failed, broken)] == [True, False, False]
    assert wanted(broken, "all")


def test_episode_filter_without_metadata_reads_the_events(tmp_path: Path) -> None:
    """A file whose recorder never wrote its metadata (killed): the events decide."""

    def ep(**info: object) -> Episode:
        return Episode("f", "0" * 64, tmp_path, {"metadata": {}, **info})

    cut = ep(task="insert_t", seed=3, episode=0)  # a start event, no stop
    shutdown = ep(task="insert_t", seed=3, episode=0, success=False, reason="shutdown")
    ended = ep(task="insert_t", seed=3, episode=0, success=True, reason="success")
    plain = ep()  # no episode events at all: not an episode recording
    cases = (cut, shutdown, ended, plain)
    assert [wanted(e, "complete") for e in cases] == [False, False, True, True]
    assert [wanted(e, "success") for e in cases] == [False, False, True, False]
    assert all(wanted(e, "all") for e in cases)


def test_training_takes_every_complete_episode_of_a_session_file(tmp_path: Path) -> None:
    """A session file (`htd record --split none`) of three episodes, one cut short, beside
    a per-episode file: training takes the session's two complete episodes and the file."""
    from tests.helpers import session_file

    data = tmp_path / "data"
    session_file(data / "session")
    write_synthetic_episode(data / "per_episode.mcap", seed=3, seconds=0.5)
    model = {"cameras": ("head_left",), "image_hw": (32, 32), "horizon": 3}
    cfg = TrainConfig(preset="htd_no_touch_td", model=model, data=str(data),
                      cache_dir=str(tmp_path / "cache"))  # fmt: skip
    eps = load_episodes(cfg, rank=0)
    assert [(Path(e.source).parent.name, e.meta["seed"], len(e)) for e in eps] == [
        ("data", 3, 16), ("session", 7, 10), ("session", 9, 13)]  # fmt: skip
    assert [e.meta.get("part") for e in eps] == [None, 0, 2]
    files = provenance(eps[:2], eps[2:], 1)["files"]
    assert ["part" in f for f in files] == [False, True, True]
    assert [f["part"] for f in files[1:]] == [0, 2]
    every = load_episodes(dataclasses.replace(cfg, episodes="all"), rank=0)
    assert [e.meta["seed"] for e in every] == [3, 7, 8, 9]
    success = load_episodes(dataclasses.replace(cfg, episodes="success"), rank=0)
    assert [e.meta["seed"] for e in success] == [7]  # the synthetic episode fails
