"""The LBC training env on MuJoCo Warp (training/lbc/physics.py): the same environment
definition as the MuJoCo loop, run here on Warp's CPU device (the GPU path at scale).

Warp compiles MuJoCo Warp's kernels on first use (about a minute on this CPU, then cached
under ~/.cache/warp), so the warp env is built once for the module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.lbc.env import EnvConfig, LBCEnv, build_training_model
from training.lbc.ppo import PPOConfig
from training.lbc.randomization import RandomizationConfig
from training.lbc.train import RunConfig, train_teacher

pytest.importorskip("mujoco_warp")

#: Warp compiles its kernels on first use: the first Warp test costs ~60 s with a cold kernel
#: cache (~/.cache/warp), ~8 s with a warm one. The engine's tests are `slow` for that; the
#: config checks below build no Warp data and stay in the default suite.
warp_physics = pytest.mark.slow

N = 3
ENV = EnvConfig(num_envs=N, seed=7, randomization=RandomizationConfig(noise=False, push_vel=0.0))


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return build_training_model("rigid")


@pytest.fixture(scope="module")
def pair(model):  # type: ignore[no-untyped-def]
    """The same env (seed, randomized robots) on both engines."""
    cpu = LBCEnv(ENV, model)
    warp = LBCEnv(EnvConfig(**{**ENV.__dict__, "physics": "warp"}), build_training_model("rigid"))
    return cpu, warp


@warp_physics
def test_warp_steps_the_same_randomized_robots_as_the_mujoco_loop(pair) -> None:  # type: ignore[no-untyped-def]
    cpu, warp = pair
    r_cpu, r_warp = cpu.randomizer, warp.randomizer
    assert len(set(r_cpu.friction.tolist())) == N  # every robot its own parameters
    np.testing.assert_array_equal(r_cpu.kp, r_warp.kp)
    mass = warp.physics.m.body_mass.numpy()
    assert mass.shape == (N, cpu.model.nbody) and len(set(mass[:, cpu.pelvis].tolist())) == N
    rng = np.random.default_rng(0)
    for k in range(25):
        # policy-sized actions: with violent ones (scale 0.5, stomping) a contact transition
        # can make float32 and float64 part by centimetres, which is chaos, not a mismatch
        a = rng.normal(scale=0.2, size=(N, 15))
        o_c, rew_c, done_c, _ = cpu.step(a)
        o_w, rew_w, done_w, _ = warp.step(a)
        assert not done_c.any() and not done_w.any()
        np.testing.assert_allclose(warp.qpos, cpu.qpos, atol=1e-3, err_msg=f"step {k}")
        np.testing.assert_allclose(o_w["critic"], o_c["critic"], atol=0.05, err_msg=f"step {k}")
        np.testing.assert_allclose(rew_w, rew_c, rtol=0.01, atol=1e-3, err_msg=f"step {k}")
        np.testing.assert_allclose(warp.physics.com, cpu.physics.com, atol=1e-3)  # own masses
    f_w = warp.physics.cfrc[:, warp.feet, 5]
    np.testing.assert_allclose(f_w, cpu.physics.cfrc[:, cpu.feet, 5], rtol=0.05, atol=5.0)
    assert np.all(f_w.sum(axis=1) > 200.0)  # the feet carry the robot (~35 kg)


@warp_physics
@pytest.mark.gpu
def test_warp_on_cuda_steps_the_same_robots_as_the_mujoco_loop(model) -> None:  # type: ignore[no-untyped-def]
    """The engine at scale: MuJoCo Warp on the GPU (skipped without CUDA), same env and
    actions as the CPU loop. Looser than the Warp-CPU comparison above: the GPU's float32
    reductions run in another order."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    if wp.get_cuda_device_count() == 0:
        pytest.skip("no CUDA device")
    cpu = LBCEnv(ENV, model)
    gpu_cfg = EnvConfig(**{**ENV.__dict__, "physics": "warp", "device": "cuda:0"})
    gpu = LBCEnv(gpu_cfg, build_training_model("rigid"))
    assert str(gpu.physics.device) == "cuda:0"
    rng = np.random.default_rng(0)
    for k in range(25):
        a = rng.normal(scale=0.2, size=(N, 15))
        _, rew_c, done_c, _ = cpu.step(a)
        _, rew_g, done_g, _ = gpu.step(a)
        assert not done_c.any() and not done_g.any()
        np.testing.assert_allclose(gpu.qpos, cpu.qpos, atol=5e-3, err_msg=f"step {k}")
        np.testing.assert_allclose(rew_g, rew_c, rtol=0.05, atol=5e-3, err_msg=f"step {k}")


def _lay_down(env: LBCEnv, z: float) -> None:
    d = env.physics.d  # type: ignore[attr-defined]
    q = d.qpos.numpy()
    q[0, 3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # robot 0 on its side
    q[0, 2] = z
    q[0, env.body_qpos] = env.default_body  # in the default pose
    d.qpos.assign(q)


@warp_physics
def test_warp_fallen_robot_terminates_and_counts_floor_contacts(pair) -> None:  # type: ignore[no-untyped-def]
    _, warp = pair
    _lay_down(warp, 0.25)
    _, _, done, info = warp.step(np.zeros((N, 15)))
    assert done.tolist() == [True, False, False] and info["fallen"][0]
    assert info["terms"]["undesired_contacts"][0] < 0  # torso/arm on the floor
    assert np.all(info["terms"]["undesired_contacts"][1:] == 0.0)
    assert warp.qpos[0, 2] > 0.6  # robot 0 reset upright, in its own world only
    assert warp.physics.healthy.all()


@warp_physics
def test_warp_world_out_of_constraint_rows_is_ended_not_stepped_on(pair) -> None:  # type: ignore[no-untyped-def]
    _, warp = pair
    before = warp.physics.overflow_worlds
    _lay_down(warp, 0.15)  # sunk into the floor: ~800 constraint rows, 512 allocated
    _, _, done, info = warp.step(np.zeros((N, 15)))
    assert warp.physics.overflow_worlds == before + 1
    assert done.tolist() == [True, False, False]  # terminated (unhealthy), then reset
    assert info["terms"]["termination"][0] < 0 and warp.physics.healthy.all()
    assert warp.qpos[0, 2] > 0.6


@warp_physics
def test_ppo_iterations_on_warp_physics(tmp_path: Path) -> None:
    ppo = PPOConfig(steps_per_env=6, actor_hidden=(32, 32), critic_hidden=(32, 32),
                    num_learning_epochs=1, num_mini_batches=2)  # fmt: skip
    env = EnvConfig(num_envs=2, physics="warp", device="cpu")
    meta = train_teacher(RunConfig(out=str(tmp_path), iterations=2, env=env, ppo=ppo))
    assert meta["iteration"] == 2 and meta["samples"] == 2 * 2 * 6
    assert meta["env"]["physics"] == "warp"
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(list(r["losses"].values())).all() for r in lines)
    assert (tmp_path / "teacher.safetensors").is_file()


def test_physics_and_device_are_checked() -> None:
    with pytest.raises(ValueError, match="physics 'bullet'; valid: mujoco, warp"):
        EnvConfig(physics="bullet")
    with pytest.raises(ValueError, match="runs on 'cpu' only"):
        EnvConfig(device="cuda:0")
    with pytest.raises(ValueError, match="not a Warp device here; valid: cpu"):
        LBCEnv(EnvConfig(num_envs=1, physics="warp", device="cuda:7"))


def test_cli_physics_and_device_flags(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from htd.cli import main as htd_main
    from training.lbc import train

    seen: list[RunConfig] = []
    monkeypatch.setattr(train, "train_teacher", seen.append)
    assert htd_main(["train", "lbc", "--stage", "teacher", "--out", str(tmp_path), "--physics",
                     "warp", "--device", "cpu"]) == 0  # fmt: skip
    cfg = seen[0]
    assert cfg.env.physics == "warp" and cfg.env.device == "cpu" and cfg.device == "cpu"
    assert htd_main(["train", "lbc", "--stage", "student", "--out", str(tmp_path), "--teacher",
                     str(tmp_path), "--device", "cuda:0"]) == 2  # fmt: skip
    assert "student stage runs its networks on the CPU" in capsys.readouterr().err
