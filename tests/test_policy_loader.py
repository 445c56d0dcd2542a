"""Strict checkpoint validation: corrupt and mismatched checkpoints are refused with a reason,
and the background loader never replaces what runs with something that failed."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from common import messages as m
from common.files import sha256_file
from services.policy.loader import (
    BackgroundLoader,
    Refused,
    dry_run,
    newest_checkpoint,
    read_checkpoint,
)
from services.policy.random_checkpoint import observation_messages, random_checkpoint
from training.models import preset
from training.synthetic_episodes import tiny_model

torch.set_num_threads(1)
CFG = preset("htd", **tiny_model())


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return random_checkpoint(tmp_path_factory.mktemp("ckpt") / "good", CFG, seed=0, step=42)


def variant(good: Path, dest: Path, edit=None, weights=None) -> Path:  # type: ignore[no-untyped-def]
    """A copy of `good`; edit(meta) changes config.json, weights(state) the tensors."""
    shutil.copytree(good, dest)
    if edit is not None:
        meta = json.loads((dest / "config.json").read_text())
        edit(meta)
        (dest / "config.json").write_text(json.dumps(meta))
    if weights is not None:
        state = load_file(dest / "model.safetensors")
        weights(state)
        save_file(state, dest / "model.safetensors", metadata={"format": "htd-model/1"})
    return dest


def refusal(path: Path) -> str:
    with pytest.raises(Refused) as e:
        policy = read_checkpoint(path, 30.0)
        dry_run(policy, observation_messages((48, 64)))
    return str(e.value)


def test_a_good_checkpoint_loads_with_its_identity(good: Path) -> None:
    p = read_checkpoint(good, 30.0)
    assert p.step == 42 and p.sha256 == sha256_file(good / "model.safetensors")
    assert p.path == str(good.resolve())
    dry_run(p, observation_messages((48, 64)))
    acts, forces = p.infer(observation_messages((48, 64)), dream=True)
    assert acts["act_hand"].shape == (8, 126) and forces is not None and forces.shape == (8, 12)


def test_a_run_folder_means_its_latest(good: Path, tmp_path: Path) -> None:
    shutil.copytree(good, tmp_path / "step_0000042")
    (tmp_path / "latest").symlink_to("step_0000042")
    assert read_checkpoint(tmp_path, 30.0).path == str((tmp_path / "step_0000042").resolve())
    assert newest_checkpoint(tmp_path) == (tmp_path / "step_0000042").resolve()


def test_truncated_weights_are_refused(good: Path, tmp_path: Path) -> None:
    bad = variant(good, tmp_path / "bad")
    w = bad / "model.safetensors"
    w.write_bytes(w.read_bytes()[: w.stat().st_size // 2])
    assert "weights do not load" in refusal(bad)


def test_missing_files_and_garbage_config_are_refused(good: Path, tmp_path: Path) -> None:
    assert "no config.json" in refusal(tmp_path)
    bad = variant(good, tmp_path / "bad")
    (bad / "config.json").write_text("{not json")
    assert "config.json unreadable" in refusal(bad)


def test_weights_of_another_model_are_refused(good: Path, tmp_path: Path) -> None:
    def drop(state: dict) -> None:
        del state[sorted(state)[0]]

    assert "weights do not load" in refusal(variant(good, tmp_path / "bad", weights=drop))


def test_missing_or_wrong_stats_are_refused(good: Path, tmp_path: Path) -> None:
    def drop(meta: dict) -> None:
        del meta["extra"]["stats"]["act_hand"]

    assert "statistics for act_hand are missing" in refusal(variant(good, tmp_path / "a", drop))

    def short(meta: dict) -> None:
        meta["extra"]["stats"]["proprio_body"]["std"] = [1.0] * 3

    assert "stats.proprio_body" in refusal(variant(good, tmp_path / "b", short))

    def none(meta: dict) -> None:
        del meta["extra"]["stats"]

    assert "no normalization statistics" in refusal(variant(good, tmp_path / "c", none))


def test_a_spec_that_does_not_match_the_model_is_refused(good: Path, tmp_path: Path) -> None:
    def horizon(meta: dict) -> None:
        meta["extra"]["spec"]["horizon"] = 16

    assert "spec does not match the model config: horizon" in refusal(
        variant(good, tmp_path / "a", horizon)
    )

    def rate(meta: dict) -> None:
        meta["extra"]["spec"]["rate_hz"] = 15.0

    assert "rate_hz 15.0 != the policy rate 30.0" in refusal(variant(good, tmp_path / "b", rate))


def test_non_finite_weights_and_nan_producing_checkpoints_are_refused(
    good: Path, tmp_path: Path
) -> None:
    def nan(state: dict) -> None:
        k = next(k for k, v in state.items() if v.is_floating_point() and "expert" in k)
        state[k][...] = float("nan")

    assert "non-finite weights" in refusal(variant(good, tmp_path / "a", weights=nan))

    def overflow(meta: dict) -> None:  # finite in JSON, inf once the model unnormalizes
        meta["extra"]["stats"]["act_base"]["std"] = [1e39] * 3

    assert "dry run on the current observation gave non-finite act_base" in refusal(
        variant(good, tmp_path / "b", overflow)
    )


def test_a_dry_run_without_the_inputs_the_spec_needs_is_refused(good: Path) -> None:
    latest = observation_messages((48, 64))
    del latest[m.TACTILE_LEFT.suffix]
    with pytest.raises(Refused, match="sense/tactile/left"):
        dry_run(read_checkpoint(good, 30.0), latest)


def _wait(loader: BackgroundLoader, timeout: float = 30.0):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (r := loader.poll()) is not None:
            return r
        time.sleep(0.01)
    raise AssertionError("no load result")


def test_the_background_loader_checks_against_the_running_spec(good: Path, tmp_path: Path) -> None:
    running = read_checkpoint(good, 30.0)
    other = random_checkpoint(tmp_path / "h16", preset("htd", **{**tiny_model(), "horizon": 16}))
    twin = random_checkpoint(tmp_path / "twin", CFG, seed=5)
    obs = observation_messages((48, 64))
    loader = BackgroundLoader(30.0, lambda: obs, spec=running.spec)
    loader.start()
    try:
        loader.submit(str(other))
        r = _wait(loader)
        assert (
            r.policy is None and "spec differs from the running one: horizon: 16 != 8" in r.reason
        )
        assert "actions.act_wrist: [16, 18] != [8, 18]" in r.reason
        loader.submit(str(twin))
        r = _wait(loader)
        assert r.policy is not None and r.reason == "" and r.policy.sha256 != running.sha256
    finally:
        loader.close()


@pytest.mark.parametrize("kind", ["self-loop", "loop-pair"])
def test_a_symlink_loop_is_refused_and_the_loader_keeps_working(
    good: Path, tmp_path: Path, kind: str
) -> None:
    """#20: a checkpoint path that is a directory symlinked to itself raised outside the
    loader's `try`, killed its thread, and every later load got no answer."""
    loop = tmp_path / "loop"
    if kind == "self-loop":
        loop.symlink_to(loop)
    else:
        (tmp_path / "other").symlink_to(loop)
        loop.symlink_to(tmp_path / "other")
    loader = BackgroundLoader(30.0, lambda: observation_messages((48, 64)))
    loader.start()
    try:
        loader.submit(str(loop))
        r = _wait(loader)
        assert r.policy is None and "symlink loop" in r.reason.lower(), r.reason
        loader.submit(str(good))
        r = _wait(loader)
        assert r.policy is not None and r.reason == ""
    finally:
        loader.close()


def test_the_dry_run_waits_for_an_observation_then_gives_up(good: Path) -> None:
    loader = BackgroundLoader(30.0, lambda: None, dry_run_timeout_s=0.2)
    r = loader.load(str(good))
    assert r.policy is None and "no complete observation" in r.reason


def test_a_watched_folder_loads_each_new_checkpoint_once(good: Path, tmp_path: Path) -> None:
    watch = tmp_path / "watch"
    watch.mkdir()
    obs = observation_messages((48, 64))
    loader = BackgroundLoader(30.0, lambda: obs, watch_dir=str(watch), watch_period_s=0.05)
    loader.start()
    try:
        shutil.copytree(good, watch / ".staging")  # the trainer's temp folders are skipped
        time.sleep(0.2)
        assert loader.poll() is None
        # checkpoints appear whole, as the trainer publishes them: staged, then renamed
        (watch / ".staging").rename(watch / "ckpt_1")
        r = _wait(loader)
        assert r.policy is not None and r.path.endswith("ckpt_1")
        staged = watch / ".staging2"
        shutil.copytree(good, staged)
        w = staged / "model.safetensors"
        w.write_bytes(w.read_bytes()[:100])
        staged.rename(watch / "ckpt_2")
        r = _wait(loader)
        assert r.policy is None and r.path.endswith("ckpt_2")
        time.sleep(0.3)
        assert loader.poll() is None  # a refused checkpoint is not retried until it changes
    finally:
        loader.close()


def test_a_spare_model_of_the_same_config_is_loaded_into(good: Path, tmp_path: Path) -> None:
    from training.models import HTD

    spare = HTD(CFG).eval()
    p = read_checkpoint(good, 30.0, spare)
    assert p.model is spare
    weights = load_file(good / "model.safetensors")
    assert all(torch.equal(v, weights[k]) for k, v in spare.state_dict().items())
    other = preset("htd", **{**tiny_model(), "d_ffn": 32})
    q = read_checkpoint(random_checkpoint(tmp_path / "o", other), 30.0, spare)
    assert q.model is not spare and q.config == other  # another architecture: built anew


def test_a_spare_actor_is_refit_instead_of_traced_and_acts_as_a_fresh_one(
    good: Path, tmp_path: Path
) -> None:
    from training.models import HTD, Actor

    spare = HTD(CFG).eval()
    actor = Actor(spare)  # random weights, traced once
    traced = actor.traced
    p = read_checkpoint(good, 30.0, spare, actor)
    assert p.actor is actor and actor.traced is traced  # refit in place: no new trace
    obs = observation_messages((48, 64))
    fresh = read_checkpoint(good, 30.0)  # a new model and a newly traced actor
    assert fresh.actor is not actor
    got, _ = p.infer(obs)
    want, _ = fresh.infer(obs)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-6)
    # a loader hands the spare actor to the next load, and keeps it when a load is refused
    loader = BackgroundLoader(30.0, lambda: obs)
    loader.recycle(HTD(CFG).eval(), actor)
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    (bad / "model.safetensors").write_bytes(b"not weights")
    assert loader.load(str(bad)).policy is None
    r = loader.load(str(random_checkpoint(tmp_path / "twin", CFG, seed=5)))
    assert r.policy is not None and r.policy.actor is actor
    # another architecture is not refit: it gets its own actor
    other = preset("htd", **{**tiny_model(), "d_ffn": 32})
    q = read_checkpoint(random_checkpoint(tmp_path / "o", other), 30.0, None, actor)
    assert q.actor is not actor and q.config == other


def test_the_committed_tiny_checkpoint_loads_and_acts_with_this_code() -> None:
    """training/checkpoints/insert_t_tiny (trained on recorded insert_t episodes) must keep
    loading strictly, matching the observation/action spec, and give finite actions."""
    path = Path(__file__).parents[1] / "training" / "checkpoints" / "insert_t_tiny"
    policy = read_checkpoint(path, 30.0)
    assert policy.step > 0 and len(policy.sha256) == 64
    obs = observation_messages((72, 96))  # as collected: 96x72 cameras, resized by the model
    dry_run(policy, obs)
    acts, _ = policy.infer(obs)
    assert set(acts) == set(policy.action_keys)
    assert all(a.shape[0] == policy.config.horizon for a in acts.values())
