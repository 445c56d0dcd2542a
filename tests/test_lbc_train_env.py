"""The LBC training env: observation contract (training/lbc/student.py, DESIGN §4b), the fallen
rule, randomization, commands and arm motion (training/lbc/env.py and friends)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from common import messages as m
from common import robot, spatial
from common.commands import HIGH, LOW, Command
from services.lbc.backend import Proprio
from services.lbc.rl import ObsBuilder
from training.lbc.arm_motion import ArmConfig, ArmMotion, load_arm_clips
from training.lbc.curriculum import CommandCurriculum, CurriculumConfig
from training.lbc.env import EnvConfig, LBCEnv, build_training_model
from training.lbc.randomization import RandomizationConfig
from training.lbc.student import OBS_DIM, expected_spec

NO_RAND = RandomizationConfig(enabled=False)


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return build_training_model("rigid")


def proprio(env: LBCEnv, i: int) -> Proprio:
    q, v = env.qpos[i], env.qvel[i]
    rot = spatial.quat_to_mat(q[None, 3:7])[0]
    return Proprio(q=q[env.body_qpos], dq=v[env.body_dof], base_pos=q[0:3], base_quat=q[3:7],
                   base_lin_vel=v[0:3], base_ang_vel=v[3:6], gravity=rot.T @ [0.0, 0.0, -1.0],
                   torso_quat=env.physics.xquat[i, 1])  # fmt: skip


def test_observation_groups_follow_the_contracts(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=3, randomization=NO_RAND), model)
    obs = env.reset()
    assert {k: v.shape for k, v in obs.items()} == {
        "policy": (3, 60),
        "critic": (3, 60),
        "privileged": (3, 11),
        "student": (3, OBS_DIM),
    }
    assert all(v.dtype == np.float32 for v in obs.values())
    spec = expected_spec()
    assert spec["obs_dim"] == 160 and spec["action_dim"] == 15
    p = obs["policy"]
    np.testing.assert_allclose(p[:, 6:13], env.cmd, atol=1e-6)  # command block, Command order
    np.testing.assert_allclose(p[:, 3:6], [[0, 0, -1]] * 3, atol=0.05)  # upright at reset
    np.testing.assert_allclose(p[:, 43:58], 0.0)  # no action yet
    assert set(np.unique(p[:, 58:60])) <= {0.0, 1.0}
    np.testing.assert_array_equal(obs["student"][:, :58], p[:, :58])  # 58 = 60 - contact bits
    np.testing.assert_array_equal(obs["critic"], p)  # no noise configured
    q_lower = env.qpos[:, env.lower_qpos] - np.array(robot.DEFAULT_POSE[robot.LOWER])
    np.testing.assert_allclose(p[:, 13:28], q_lower, atol=1e-6)


def test_student_obs_equals_the_deployed_obs_builder(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=2, randomization=NO_RAND), model)
    obs = env.reset()
    ob = ObsBuilder()
    ob.reset(proprio(env, 0))
    rng = np.random.default_rng(1)
    for _ in range(6):
        want = ob.build(Command(*env.cmd[0]), proprio(env, 0))
        np.testing.assert_allclose(obs["student"][0], want, atol=1e-5)
        a = rng.normal(scale=0.3, size=(2, 15))
        ob.push(a[0])
        obs, _, done, _ = env.step(a)
        assert not done[0]


def test_fallen_rule_terminates_with_the_penalty(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=2, randomization=NO_RAND), model)
    env.reset()
    d = env.physics.datas[0]
    d.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # lying on its side
    d.qpos[2] = 0.5
    _, reward, done, info = env.step(np.zeros((2, 15)))
    assert done.tolist() == [True, False]
    assert info["fallen"][0] and not info["time_outs"][0]
    assert info["terms"]["termination"][0] == pytest.approx(-200 * 0.02)
    assert info["terms"]["termination"][1] == 0.0
    assert reward[0] < reward[1]
    assert env.pop_finished()[0][2] is False  # not a time-out
    assert env.qpos[0, 2] > 0.6  # reset upright


def test_time_out_is_not_termination(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=1, episode_s=0.06, randomization=NO_RAND), model)
    env.reset()
    for _ in range(3):  # max_episode_length = 3 control steps
        _, _, done, info = env.step(np.zeros((1, 15)))
    assert done[0] and info["time_outs"][0]
    assert info["terms"]["termination"][0] == 0.0


def test_randomization_per_robot_into_its_chunks_model(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=4, physics_threads=2), model)
    r, c = env.randomizer, RandomizationConfig()
    assert np.all((r.friction >= c.friction[0]) & (r.friction <= c.friction[1]))
    assert np.all(np.abs(r.mass_delta) <= 5.0) and len(set(r.mass_delta.tolist())) == 4
    nominal = r.nominal["mass"]
    ph = env.physics
    assert [list(k) for k in ph.chunks] == [[0, 1], [2, 3]]  # type: ignore[attr-defined]
    m2 = ph._apply(2)  # type: ignore[attr-defined]  # robot 2's row, as before it steps
    assert m2 is ph.models[1] and m2 is not model  # type: ignore[attr-defined]
    assert m2.body_mass[env.pelvis] == pytest.approx(nominal + r.mass_delta[2])
    assert m2.geom_friction[0, 0] == pytest.approx(r.friction[2])
    np.testing.assert_allclose(m2.actuator_gainprm[env.lower_act, 0], r.kp[2])
    np.testing.assert_allclose(m2.actuator_biasprm[env.lower_act, 1:3], -np.stack(
        [r.kp[2], r.kd[2]], axis=1))  # fmt: skip
    obs, *_ = env.step(np.zeros((4, 15)))
    assert model.body_mass[env.pelvis] == nominal  # the shared model stays nominal
    assert not np.array_equal(obs["policy"], obs["critic"])  # observation noise
    noise = obs["policy"][:, 13:28] - obs["critic"][:, 13:28]
    assert np.all(np.abs(noise) <= 0.01 + 1e-6)


def test_commands_and_height_curriculum() -> None:
    cur = CommandCurriculum(CurriculumConfig())
    rng = np.random.default_rng(0)
    cmd = cur.sample(rng, 2000)
    assert cmd[:, 3].min() >= 0.5 and cmd[:, 3].max() <= HIGH.height
    assert np.all(cmd >= np.array(LOW)) and np.all(cmd <= np.array(HIGH))
    assert 0.1 < np.mean(np.all(cmd[:, :3] == 0, axis=1)) < 0.3  # standing share
    assert not cur.update(height_tracking=0.3, survival=0.9)
    levels = 0
    while cur.update(height_tracking=0.9, survival=0.9):
        levels += 1
    assert cur.height_low == pytest.approx(LOW.height) and levels == 3
    small = CommandCurriculum(CurriculumConfig(range_start=0.5))
    assert np.abs(small.sample(rng, 500)[:, 5]).max() <= 0.5 * HIGH.pitch


def test_arm_motion_is_smooth_and_within_limits(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=1, randomization=NO_RAND), model)
    limits = model.actuator_ctrlrange[env.upper_act]
    arms = ArmMotion(ArmConfig(fraction=1.0), 5, limits, np.random.default_rng(0))
    traj = np.stack([arms.step() for _ in range(300)])  # 6 s
    assert np.all(traj >= limits[:, 0] - 1e-9) and np.all(traj <= limits[:, 1] + 1e-9)
    assert np.max(np.abs(np.diff(traj, axis=0))) < 0.2  # no jumps between 20 ms ticks
    assert np.ptp(traj, axis=0).min() > 0.05  # every joint moves


def test_arm_replay_from_mcap(tmp_path: Path, model) -> None:  # type: ignore[no-untyped-def]
    from training.synthetic_episodes import EpisodeWriter

    q = np.zeros((50, robot.N_JOINTS))
    q[:, robot.UPPER] = np.linspace(0, 0.5, 50)[:, None]
    with EpisodeWriter(tmp_path / "ep.mcap") as w:
        for k in range(50):
            msg = m.JointState(q=q[k], dq=np.zeros(robot.N_JOINTS), tau=np.zeros(robot.N_JOINTS))
            w.write(m.JOINTS, msg, sim_ns=k * 20_000_000)
    (clip,) = load_arm_clips(tmp_path)
    assert clip.shape == (50, 14)
    np.testing.assert_allclose(clip[:, 0], np.linspace(0, 0.5, 50))
    env = LBCEnv(EnvConfig(num_envs=2, randomization=NO_RAND,
                           arms=ArmConfig(mcap=str(tmp_path), replay_prob=1.0)), model)  # fmt: skip
    assert np.all(env.arms.clip == 0)
    frame = env.arms.frame.copy()
    out = env.arms.step()
    np.testing.assert_allclose(out[:, 0], clip[frame % 50, 0])


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="hands"):
        EnvConfig(hands="soft")
    with pytest.raises(ValueError, match="height_start"):
        CurriculumConfig(height_start=0.2)
    with pytest.raises(ValueError, match="friction"):
        RandomizationConfig(friction=(1.0, 0.5))
    assert replace(EnvConfig(), num_envs=2).num_envs == 2


def test_undesired_contacts_count_the_floor_not_self_contacts(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=1, randomization=NO_RAND), model)
    env.reset()
    d = env.physics.datas[0]
    d.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]  # on its side, on the floor
    d.qpos[2] = 0.15
    _, _, _, info = env.step(np.zeros((1, 15)))
    assert info["terms"]["undesired_contacts"][0] < 0
    standing = LBCEnv(EnvConfig(num_envs=1, randomization=NO_RAND), model)
    _, _, _, info = standing.step(np.zeros((1, 15)))
    assert info["terms"]["undesired_contacts"][0] == 0.0


def test_randomized_base_mass_moves_the_com_it_reports(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=3, randomization=RandomizationConfig(noise=False)), model)
    env.step(np.zeros((3, 15)))
    fields = env.randomizer.world_fields()
    for i, d in enumerate(env.physics.datas):
        mass = fields["body_mass"][i]
        root = model.body_rootid == model.body_rootid[env.pelvis]
        true = (mass[root, None] * d.xipos[root]).sum(axis=0) / mass[root].sum()
        np.testing.assert_allclose(env.physics.com[i], true, atol=1e-9)  # with its own mass


def test_world_fields_rebuild_only_the_robots_drawn(model) -> None:  # type: ignore[no-untyped-def]
    env = LBCEnv(EnvConfig(num_envs=3), model)
    r = env.randomizer
    before = {k: v.copy() for k, v in r.world_fields().items()}
    r.draw(np.random.default_rng(5), np.array([1]))
    after = r.world_fields()
    for k in before:
        np.testing.assert_array_equal(after[k][[0, 2]], before[k][[0, 2]])
    np.testing.assert_allclose(after["actuator_gainprm"][1, env.lower_act, 0], r.kp[1])
    assert after["body_mass"][1, env.pelvis] == pytest.approx(r.nominal["mass"] + r.mass_delta[1])
    assert not np.array_equal(after["actuator_gainprm"][1], before["actuator_gainprm"][1])


def _rollout(model, threads: int) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray], LBCEnv]:  # type: ignore[no-untyped-def]
    """5 randomized robots (noise, pushes every few steps), 12 control steps with two
    time-outs each and robot 0 laid on the floor at step 3 (a termination reset)."""
    rand = RandomizationConfig(push_interval_s=(0.04, 0.1))
    env = LBCEnv(EnvConfig(num_envs=5, seed=11, episode_s=0.1, physics_threads=threads,
                           randomization=rand), model)  # fmt: skip
    rng = np.random.default_rng(4)
    obs, rows = [env.reset()], []
    for k in range(12):
        if k == 3:
            d = env.physics.datas[0]  # type: ignore[attr-defined]
            d.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]
            d.qpos[2] = 0.15
        o, r, done, info = env.step(rng.normal(scale=0.4, size=(5, 15)))
        if k == 3:  # on the floor: terminated, its floor contacts counted
            assert done[0] and info["terms"]["undesired_contacts"][0] < 0
        obs.append(o)
        rows += [r, done, info["fallen"], *info["terms"].values()]
    return obs, rows, env


def test_physics_threads_give_the_serial_results_bitwise(model) -> None:  # type: ignore[no-untyped-def]
    (o1, r1, e1), (o2, r2, e2) = _rollout(model, 1), _rollout(model, 2)
    assert e1.physics.threads == 1 and e2.physics.threads == 2  # type: ignore[attr-defined]
    for a, b in zip(o1, o2, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for x, y in zip(r1, r2, strict=True):
        np.testing.assert_array_equal(x, y)
    ended = [len(e.finished) for e in (e1, e2)]
    assert ended[0] == ended[1] >= 10 and not all(t for *_, t in e1.finished)  # a fall too
    np.testing.assert_array_equal(e1.randomizer.friction, e2.randomizer.friction)
    for name in ("qpos", "qvel", "cfrc", "env_contact", "com"):
        np.testing.assert_array_equal(getattr(e1.physics, name), getattr(e2.physics, name))


def test_physics_threads_config() -> None:
    import os

    cores = len(os.sched_getaffinity(0))
    assert EnvConfig().physics_threads == 0  # all cores by default
    assert LBCEnv(EnvConfig(num_envs=64, randomization=NO_RAND)).physics.threads == min(cores, 64)  # type: ignore[attr-defined]
    assert LBCEnv(EnvConfig(num_envs=2, physics_threads=8)).physics.threads == 2  # type: ignore[attr-defined]
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match=r"EnvConfig.physics_threads must be an int >= 0"):
            EnvConfig(physics_threads=bad)  # type: ignore[arg-type]


def test_physics_threads_reach_the_env_from_the_cli(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("rsl_rl")
    from htd.cli import main as htd_main
    from training.lbc import train

    seen: list = []  # type: ignore[type-arg]
    monkeypatch.setattr(train, "train_teacher", seen.append)
    args = ["train", "lbc", "--stage", "teacher", "--out", str(tmp_path), "--set"]
    assert htd_main([*args, "env.physics_threads=3"]) == 0
    assert seen[0].env.physics_threads == 3
    assert htd_main([*args, "env.physics_threads=-2"]) == 2
    assert "EnvConfig.physics_threads must be an int >= 0" in capsys.readouterr().err
    assert htd_main([*args, "env.physics_threads=2.5"]) == 2
    assert "env.physics_threads=2.5: expected int" in capsys.readouterr().err


def test_bench_physics_threads_flag(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from htd.cli import main as htd_main

    bench = ["bench", "lbc-physics", "--envs", "2", "--steps", "1"]
    assert htd_main([*bench, "--threads", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["physics_threads"] == 2 and res["envs"] == 2 and res["steps_per_s"] > 0
    assert htd_main([*bench, "--threads", "-1"]) == 2
    assert "--threads -1: must be >= 0" in capsys.readouterr().err
