"""The compiled G1 + hands model: compiles, names/order, gains, coupling, fixed base."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common import robot
from common.g1 import meshes
from common.g1.cameras import CAMERAS
from common.g1.model import G1ModelConfig, build_model
from common.g1.rates import PHYSICS_DT
from services.sim.tasks import TASKS, make_task


@pytest.fixture(scope="module")
def built() -> tuple[mujoco.MjModel, object]:
    return build_model(G1ModelConfig())


@pytest.mark.parametrize(
    "cfg",
    [G1ModelConfig(), G1ModelConfig(fixed_base=True), G1ModelConfig(tactile=False, visual_keep=1.0),
     G1ModelConfig(substeps=2)],
    ids=["default", "fixed_base", "no_tactile_full_meshes", "substeps2"],
)  # fmt: skip
def test_every_model_compiles(cfg: G1ModelConfig) -> None:
    model, ix = build_model(cfg)
    assert model.opt.timestep == pytest.approx(PHYSICS_DT / cfg.substeps)
    assert model.nu == robot.N_BODY + 2 * robot.N_HAND_ACT
    assert (ix.free_qpos < 0) == cfg.fixed_base


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_scene_compiles(task: str) -> None:
    model, _ = build_model(G1ModelConfig(), make_task(task))
    assert model.nbody > 0


def test_config_validated() -> None:
    with pytest.raises(ValueError, match="substeps"):
        G1ModelConfig(substeps=0)
    with pytest.raises(ValueError, match="visual_keep"):
        G1ModelConfig(visual_keep=0.0)


def test_joint_names_and_state_order(built) -> None:
    model, ix = built
    by_qpos = {int(model.jnt_qposadr[j]): model.joint(j).name for j in range(model.njnt)}
    assert [by_qpos[int(a)] for a in ix.joint_qpos] == [*robot.BODY_JOINTS, *robot.HAND_JOINTS]
    assert [model.actuator(int(a)).name for a in ix.body_act] == list(robot.BODY_JOINTS)
    for side, hand in zip(robot.SIDES, ix.hands, strict=True):
        names = [model.actuator(int(a)).name for a in hand.act]
        assert names == [f"{side}_hand_{a}" for a in robot.HAND_ACTUATORS]
    assert all(model.camera(c).id >= 0 for c in CAMERAS)


def test_gains_and_effort_limits(built) -> None:
    model, ix = built
    act = ix.body_act
    np.testing.assert_allclose(model.actuator_gainprm[act, 0], robot.BODY_KP)
    np.testing.assert_allclose(-model.actuator_biasprm[act, 2], robot.BODY_KD)
    np.testing.assert_allclose(model.actuator_forcerange[act, 1], robot.BODY_EFFORT_LIMIT)
    stock = mujoco.MjModel.from_xml_path(str(meshes.g1_xml()))
    for name, limit in zip(robot.BODY_JOINTS, robot.BODY_EFFORT_LIMIT, strict=True):
        assert stock.jnt_actfrcrange[stock.joint(name).id, 1] == pytest.approx(limit)


def test_visual_meshes_decimated(built) -> None:
    model, _ = built
    visual = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
              and model.geom_group[g] == 2]  # fmt: skip
    faces = sum(int(model.mesh_facenum[model.geom_dataid[g]]) for g in visual)
    assert 0 < faces < 0.1 * 393_270


def _settle(model: mujoco.MjModel, ix, steps: int, hand_q: np.ndarray) -> mujoco.MjData:
    data = mujoco.MjData(model)
    data.qpos[ix.body_qpos] = robot.DEFAULT_POSE
    data.ctrl[ix.body_act] = robot.DEFAULT_POSE
    for hand in ix.hands:
        data.ctrl[hand.act] = hand_q
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return data


def test_coupling_holds_after_stepping() -> None:
    model, ix = build_model(G1ModelConfig(fixed_base=True, tactile=False))
    data = _settle(model, ix, 200, np.array([0.3, 0.6, 0.9, 1.2, 0.4, 0.8]))
    joints = list(robot.HAND_JOINTS_ONE)
    for hand in ix.hands:
        q = data.qpos[hand.qpos]
        for follower, leader, ratio in robot.HAND_COUPLINGS:
            assert q[joints.index(follower)] == pytest.approx(
                ratio * q[joints.index(leader)], abs=5e-3
            )
        np.testing.assert_allclose(q[[joints.index(j) for j in robot.HAND_ACT_JOINTS]],
                                   [0.3, 0.6, 0.9, 1.2, 0.4, 0.8], atol=0.03)  # fmt: skip


def test_fixed_base_pins_pelvis() -> None:
    cfg = G1ModelConfig(fixed_base=True, tactile=False)
    model, ix = build_model(cfg)
    assert not any(model.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    data = _settle(model, ix, 100, np.zeros(6))
    np.testing.assert_allclose(data.xpos[ix.pelvis_body], [0, 0, cfg.fixed_base_height])


def test_noslip_pass_is_configured_on_the_model(built) -> None:
    """The no-slip pass (held grasps, docs/sim.md) is on by default and configurable."""
    assert built[0].opt.noslip_iterations == G1ModelConfig().noslip_iterations > 0
    model, _ = build_model(G1ModelConfig(noslip_iterations=0, tactile=False))
    assert model.opt.noslip_iterations == 0
    with pytest.raises(ValueError, match="noslip"):
        G1ModelConfig(noslip_iterations=-1)
