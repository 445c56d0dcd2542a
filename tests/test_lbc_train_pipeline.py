"""Teacher PPO (rsl-rl) and student DAgger end to end on a few robots, the checkpoints, resume
and the CLI (training/lbc/{ppo,dagger,train,cli}.py)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from common.commands import NEUTRAL
from htd.cli import main as htd_main
from services.lbc.backend import Proprio
from services.lbc.rl import RLBackend
from training.lbc.dagger import DaggerConfig
from training.lbc.env import EnvConfig
from training.lbc.infer import DIGEST_KEY, MODEL_KEY
from training.lbc.ppo import PPOConfig
from training.lbc.student import (
    OBS_DIM,
    check_spec,
    load_student,
    load_student_with_config,
    model_digest,
    weights_digest,
)
from training.lbc.train import RunConfig, train_student, train_teacher

pytest.importorskip("rsl_rl")

SMALL_PPO = PPOConfig(steps_per_env=8, actor_hidden=(32, 32), critic_hidden=(32, 32),
                      num_learning_epochs=2, num_mini_batches=2)  # fmt: skip
SMALL_DAGGER = DaggerConfig(hidden=(32, 32), steps_per_iter=8, epochs=2, batch_size=32)
ENV = EnvConfig(num_envs=3)


@pytest.fixture(scope="module")
def teacher_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("teacher")
    train_teacher(RunConfig(out=str(out), iterations=3, env=ENV, ppo=SMALL_PPO, save_every=2))
    return out


def test_ppo_iterations_give_finite_losses(teacher_dir: Path) -> None:
    lines = [json.loads(x) for x in (teacher_dir / "log.jsonl").read_text().splitlines()]
    assert [r["it"] for r in lines] == [1, 2, 3]
    for r in lines:
        assert all(math.isfinite(v) for v in r["losses"].values())
        assert math.isfinite(r["reward"]) and set(r["terms"]) >= {"lin_vel", "termination"}
    meta = json.loads((teacher_dir / "teacher.json").read_text())
    assert meta["iteration"] == 3 and meta["samples"] == 3 * 3 * 8
    assert meta["ppo"]["actor_hidden"] == [32, 32]


def test_teacher_resumes_from_its_checkpoint(teacher_dir: Path, tmp_path: Path) -> None:
    meta = train_teacher(RunConfig(out=str(tmp_path), iterations=1, resume=str(teacher_dir),
                                   env=ENV, ppo=PPOConfig()))  # fmt: skip
    assert meta["iteration"] == 4 and meta["samples"] == 4 * 3 * 8
    assert list(meta["ppo"]["actor_hidden"]) == [
        32,
        32,
    ]  # the resumed run's network, not the flag's
    assert json.loads((tmp_path / "log.jsonl").read_text().splitlines()[0])["it"] == 4


def test_a_resumed_teacher_can_restart_its_learning_rate(teacher_dir: Path, tmp_path: Path) -> None:
    saved = json.loads((teacher_dir / "teacher.json").read_text())["learning_rate"]
    kept = train_teacher(RunConfig(out=str(tmp_path / "a"), iterations=0,
                                   resume=str(teacher_dir), env=ENV, ppo=PPOConfig()))  # fmt: skip
    new = train_teacher(RunConfig(out=str(tmp_path / "b"), iterations=0, resume=str(teacher_dir),
                                  env=ENV, ppo=PPOConfig(), restart_lr=saved / 3))  # fmt: skip
    assert kept["learning_rate"] == saved and new["learning_rate"] == saved / 3


def test_restart_lr_is_refused_where_it_would_be_ignored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert htd_main(["train", "lbc", "--stage", "teacher", "--out", str(tmp_path),
                     "--restart-lr", "1e-4"]) == 2  # fmt: skip
    assert "only with --stage teacher --resume" in capsys.readouterr().err
    assert htd_main(["train", "lbc", "--stage", "student", "--teacher", str(tmp_path), "--out",
                     str(tmp_path / "s"), "--resume", str(tmp_path), "--restart-lr",
                     "1e-4"]) == 2  # fmt: skip
    assert "only with --stage teacher --resume" in capsys.readouterr().err


def test_dagger_student_loads_in_the_rl_backend(teacher_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "student"
    meta = train_student(RunConfig(out=str(out), iterations=2, teacher=str(teacher_dir),
                                   env=ENV, dagger=SMALL_DAGGER))  # fmt: skip
    assert meta["iteration"] == 2 and math.isfinite(meta["last"]["loss"])
    policy, spec = load_student(out)
    assert check_spec(spec) == []
    assert float(policy.get_buffer("obs_std").min()) > 0
    assert bool(torch.any(policy.get_buffer("obs_mean") != 0))
    record = json.loads((out / "record.json").read_text())
    assert record["teacher_iteration"] == 3 and record["samples"] == 2 * 3 * 8
    backend = RLBackend(out)
    p = Proprio(q=np.zeros(29), dq=np.zeros(29), base_pos=np.array([0, 0, 0.7]),
                base_quat=np.array([1.0, 0, 0, 0]), base_lin_vel=np.zeros(3),
                base_ang_vel=np.zeros(3), gravity=np.array([0, 0, -1.0]),
                torso_quat=np.array([1.0, 0, 0, 0]))  # fmt: skip
    backend.reset(p)
    for _ in range(3):
        target = backend.act(NEUTRAL, p)
        assert target.shape == (15,) and np.all(np.isfinite(target))
    resumed = train_student(RunConfig(out=str(out), iterations=1, teacher=str(teacher_dir),
                                      resume=str(out), env=ENV, dagger=SMALL_DAGGER))  # fmt: skip
    assert resumed["iteration"] == 3
    if (out / "policy.onnx").exists():
        onnx = pytest.importorskip("onnx")
        onnx.checker.check_model(str(out / "policy.onnx"))
        # the resumed run's export carries the digests of its own weights and config.json
        props = {p.key: p.value for p in onnx.load(str(out / "policy.onnx")).metadata_props}
        policy, config = load_student_with_config(out)
        assert props[DIGEST_KEY] == weights_digest(policy.state_dict())
        assert props[MODEL_KEY] == model_digest(policy.state_dict(), config)
        assert RLBackend(out, runtime="onnx").runtime == "onnx"


def test_cli_overrides_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "lbc", "--stage", "teacher", "--iterations", "1", "--envs", "2", "--out",
            str(tmp_path / "t"), "--set", "ppo.steps_per_env=4", "--set",
            "ppo.actor_hidden=[16]", "--set", "ppo.critic_hidden=[16]",
            "--set", "randomization.enabled=false", "--set", "rewards.sigma_h=0.05"]  # fmt: skip
    assert htd_main(argv) == 0
    meta = json.loads((tmp_path / "t" / "teacher.json").read_text())
    assert meta["env"]["randomization"]["enabled"] is False
    assert meta["env"]["rewards"]["sigma_h"] == 0.05 and meta["samples"] == 8
    assert htd_main([*argv[:10], "--set", "ppo.nope=1"]) == 2
    assert "valid" in capsys.readouterr().err
    assert htd_main([*argv[:10], "--set", "foo.bar=1"]) == 2
    assert "unknown section" in capsys.readouterr().err
    with pytest.raises(ValueError, match="teacher"):
        train_student(RunConfig(out=str(tmp_path / "s"), iterations=1, env=replace(ENV)))


def test_shipped_student_checkpoint_loads() -> None:
    shipped = Path(__file__).resolve().parents[1] / "training/lbc/checkpoints/student"
    if not (shipped / "config.json").exists():
        pytest.skip("no shipped student checkpoint")
    policy, spec = load_student(shipped)
    assert check_spec(spec) == []
    record = json.loads((shipped / "record.json").read_text())
    assert record["stage"] == "student" and record["samples"] > 0
    x = torch.randn(3, OBS_DIM)
    out = policy(x).detach()
    assert out.shape == (3, 15) and bool(torch.all(torch.isfinite(out)))
    if (shipped / "policy.onnx").exists():
        reference = pytest.importorskip("onnx.reference")
        y = reference.ReferenceEvaluator(str(shipped / "policy.onnx")).run(None, {"obs": x.numpy()})
        np.testing.assert_allclose(y[0], out.numpy(), atol=1e-4)
