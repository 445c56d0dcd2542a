"""The pure IK problem: convergence, unreachable targets, limits, the frozen lower body."""

from __future__ import annotations

import dataclasses

import mink
import mujoco
import numpy as np
import pytest

from common import robot
from services.ik import tasks as ik_tasks
from services.ik.bench import sample_targets
from services.ik.model import IKModel, build_ik_model
from services.ik.tasks import (
    IKParams,
    IKTasks,
    arm_velocity,
    make_tasks,
    nominal_q,
    set_wrist_targets,
    solve,
    wrist_errors,
)


@pytest.fixture(scope="module")
def ik() -> IKModel:
    return build_ik_model()


@pytest.fixture(scope="module")
def tasks(ik: IKModel) -> IKTasks:
    return make_tasks(ik, IKParams())


def _conf(ik: IKModel, q: np.ndarray | None = None) -> mink.Configuration:
    conf = mink.Configuration(ik.model)
    conf.update(nominal_q(ik) if q is None else q)
    return conf


def _wrist_pose(conf: mink.Configuration, ik: IKModel) -> tuple[np.ndarray, np.ndarray]:
    pos = conf.data.xpos[list(ik.wrist_body)].copy()
    quat = np.array(
        [mink.SO3.from_matrix(conf.data.xmat[b].reshape(3, 3)).wxyz for b in ik.wrist_body]
    )
    return pos, quat


def test_params_checked() -> None:
    with pytest.raises(ValueError, match="max_iters"):
        IKParams(max_iters=0)
    with pytest.raises(ValueError, match="position_cost"):
        IKParams(position_cost=0.0)


def test_robot_frame_is_pelvis(ik: IKModel) -> None:
    conf = _conf(ik)
    np.testing.assert_allclose(conf.data.xpos[ik.model.body("pelvis").id], 0.0, atol=1e-12)
    assert len(ik.arm_dof) == robot.N_UPPER and len(ik.frozen_dof) == ik.model.nv - 14


def test_reachable_targets_converge(ik: IKModel, tasks: IKTasks) -> None:
    pos, quat = sample_targets(ik, 6, np.random.default_rng(3))
    p = dataclasses.replace(IKParams(), max_iters=30)
    for k in range(len(pos)):
        conf = _conf(ik)
        set_wrist_targets(tasks, pos[k], quat[k])
        res = solve(conf, ik, tasks, p)
        if res.converged:
            assert res.pos_err.max() <= p.pos_tol and res.rot_err.max() <= p.rot_tol
    # a small move from nominal always converges, in a few iterations
    conf = _conf(ik)
    pos0, quat0 = _wrist_pose(conf, ik)
    set_wrist_targets(tasks, pos0 + [0.05, 0.0, 0.03], quat0)
    res = solve(conf, ik, tasks, IKParams())
    assert res.converged and res.iters <= 8
    assert np.all(res.q_arm >= ik.arm_range[:, 0] - 1e-9)
    assert np.all(res.q_arm <= ik.arm_range[:, 1] + 1e-9)


def test_unreachable_target_settles_without_oscillation(ik: IKModel, tasks: IKTasks) -> None:
    conf = _conf(ik)
    pos0, quat0 = _wrist_pose(conf, ik)
    far = pos0.copy()
    far[0] += [0.6, 0.4, 0.2]  # ~1 m from the left shoulder: out of reach
    set_wrist_targets(tasks, far, quat0)
    p = IKParams()
    steps, residuals = [], []
    for _ in range(25):  # 25 ticks
        q_before = conf.q[ik.body_qpos[robot.UPPER]].copy()
        res = solve(conf, ik, tasks, p)
        steps.append(np.abs(res.q_arm - q_before).max())
        residuals.append(res.pos_err[0])
    assert residuals[-1] > 0.1  # reports the residual: it is far
    # settled at (about) the closest pose it found; the posture cost costs < 1 mm of reach
    assert residuals[-1] <= min(residuals) + 1e-3
    assert abs(residuals[-1] - residuals[-2]) < 1e-5
    assert max(steps[-5:]) < 1e-3  # not oscillating: the arm has stopped
    # joint velocity bounded by the velocity limit in every iteration
    assert max(steps) <= p.max_iters * p.velocity_limit * p.dt + 1e-6


def test_velocity_bounded_near_singularity(ik: IKModel, tasks: IKTasks) -> None:
    q = nominal_q(ik)
    q[ik.body_qpos[robot.UPPER]] = 0.0  # arms straight down: elbow singular
    conf = _conf(ik, q)
    pos0, quat0 = _wrist_pose(conf, ik)
    set_wrist_targets(tasks, pos0 + [[0.0, 0.0, -0.05], [0.0, 0.0, -0.05]], quat0)
    p = IKParams()
    v = arm_velocity(conf, ik, tasks, p)
    assert np.all(np.isfinite(v)) and np.abs(v).max() <= p.velocity_limit + 1e-6


def test_legs_and_waist_are_not_solved(ik: IKModel, tasks: IKTasks) -> None:
    q = nominal_q(ik)
    q[ik.body_qpos[12]] = 0.3  # waist yaw
    conf = _conf(ik, q)
    pos0, quat0 = _wrist_pose(conf, ik)
    set_wrist_targets(tasks, pos0 + [0.1, 0.0, 0.1], quat0)
    solve(conf, ik, tasks, IKParams())
    lower = ik.body_qpos[robot.LOWER]
    np.testing.assert_allclose(conf.q[lower], q[lower], atol=1e-12)


def test_reduced_qp_equals_mink_dof_freezing(ik: IKModel, tasks: IKTasks) -> None:
    conf = _conf(ik)
    pos0, quat0 = _wrist_pose(conf, ik)
    set_wrist_targets(tasks, pos0 + [0.08, -0.05, 0.1], quat0)
    p = IKParams()
    ours = arm_velocity(conf, ik, tasks, p)
    ref = mink.solve_ik(conf, tasks.objective, p.dt, p.solver, damping=1e-9,
                        limits=tasks.limits, constraints=tasks.constraints)  # fmt: skip
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_reduced_qp_equals_mink_near_collisions(ik: IKModel, tasks: IKTasks) -> None:
    """The arm-space QP (built without mink.build_ik) against mink's full QP with the
    DofFreezingTask, along a path where hands come within detection range of the body."""
    conf = _conf(ik)
    pos0, quat0 = _wrist_pose(conf, ik)
    inside = pos0.copy()
    inside[0] = [0.05, 0.0, 0.2]  # the left palm frame inside the torso
    inside[1] = [0.1, 0.05, -0.15]  # the right hand in front of the hips
    set_wrist_targets(tasks, inside, quat0)
    p = IKParams()
    n_rows = 0
    for _ in range(8):
        ours = arm_velocity(conf, ik, tasks, p)
        ref = mink.solve_ik(conf, tasks.objective, p.dt, p.solver, damping=1e-9,
                            limits=tasks.limits, constraints=tasks.constraints)  # fmt: skip
        np.testing.assert_allclose(ours, ref, atol=1e-5)
        c = tasks.limits[-1].compute_qp_inequalities(conf, p.dt)
        n_rows += 0 if c.h is None else len(c.h)
        conf.integrate_inplace(ref, p.dt)
    assert n_rows > 10  # collision rows were part of the problem


def test_reported_errors_and_solver_paths(
    ik: IKModel, tasks: IKTasks, monkeypatch: pytest.MonkeyPatch
) -> None:
    """solve's residuals (from the SE(3) log) equal wrist_errors' (from the rotation
    matrices); the qpsolvers path (any solver but daqp) gives daqp's direct answer."""
    pos, quat = sample_targets(ik, 4, np.random.default_rng(5))
    p = IKParams(max_iters=3)  # stop short: residuals well above zero
    results = []
    for direct in (True, False):
        if not direct:
            monkeypatch.setattr(ik_tasks, "_DIRECT_SOLVERS", frozenset())
        for k in range(len(pos)):
            conf = _conf(ik)
            set_wrist_targets(tasks, pos[k], quat[k])
            res = solve(conf, ik, tasks, p)
            pe, re = wrist_errors(conf, ik, pos[k], quat[k])
            np.testing.assert_allclose(res.pos_err, pe, atol=1e-12)
            np.testing.assert_allclose(res.rot_err, re, atol=1e-7)
            assert res.pos_err.max() > 1e-3
            results.append(res.q_arm)
    np.testing.assert_allclose(results[: len(pos)], results[len(pos) :], atol=1e-6)


def test_collision_limit_keeps_hand_out_of_torso(ik: IKModel, tasks: IKTasks) -> None:
    conf = _conf(ik)
    pos0, quat0 = _wrist_pose(conf, ik)
    inside = pos0.copy()
    inside[0] = [0.05, 0.0, 0.2]  # the left palm frame inside the torso
    set_wrist_targets(tasks, inside, quat0)
    for _ in range(10):
        solve(conf, ik, tasks, IKParams())
    fromto = np.zeros(6)
    closest = min(
        mujoco.mj_geomDistance(ik.model, conf.data, a, b, 0.1, fromto)
        for a in ik.arm_geoms[0]
        for b in ik.body_geoms
    )
    assert closest > 0.0  # never penetrates
