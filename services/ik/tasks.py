"""The upper-body IK problem (mink), built once, and the solve loop. No bus, no clock.

    ik = build_ik_model()
    tasks = make_tasks(ik, IKParams())
    conf = mink.Configuration(ik.model)
    conf.update(q)                                   # q: (nq,) with the measured legs/waist
    set_wrist_targets(tasks, pos, quat)               # (2, 3) [m], (2, 4) wxyz, robot frame
    res = solve(conf, ik, tasks, IKParams())          # up to max_iters QPs; conf is updated

Tasks: one frame task per wrist (position + orientation), a posture task towards the nominal
arm pose, a damping task. Limits: joint position limits, joint velocity limits and collision
avoidance of hands/forearms against pelvis, torso and thighs and against the other arm. The
legs and waist are held exactly (mink DofFreezingTask as an equality constraint): the solver
moves only the 14 arm dofs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import mink
import numpy as np
import qpsolvers

from common import robot

from .model import IKModel


@dataclass(frozen=True)
class IKParams:
    """Weights and limits of the IK.

    position_cost: [1/m], orientation_cost: [1/rad] of the wrist frame tasks.
    posture_cost: pull towards the nominal arm pose (keep it small: 1e-2 stalls at ~1 mm).
    damping_cost: joint-velocity damping task; lm_damping: Levenberg-Marquardt damping of the
        wrist tasks (keeps steps bounded near singularities and for unreachable targets).
    dt: integration step of one iteration [s]; velocity_limit: per arm joint [rad/s], so one
        iteration moves a joint by at most velocity_limit * dt.
    max_iters: iterations per solve (the service runs one solve per tick).
    pos_tol [m], rot_tol [rad]: stop iterating once both wrists are this close.
    collision_*: mink CollisionAvoidanceLimit (distances [m]); collision=False drops it.
    """

    position_cost: float = 1.0
    orientation_cost: float = 0.5
    posture_cost: float = 1e-4
    damping_cost: float = 1e-5
    lm_damping: float = 1e-2
    dt: float = 0.02
    velocity_limit: float = 20.0
    max_iters: int = 8
    pos_tol: float = 1e-4
    rot_tol: float = 1e-3
    collision: bool = True
    collision_min_distance: float = 0.01
    collision_detection_distance: float = 0.12
    collision_gain: float = 0.85
    solver: str = "daqp"

    def __post_init__(self) -> None:
        for name in ("position_cost", "orientation_cost", "dt", "velocity_limit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"IKParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("posture_cost", "damping_cost", "lm_damping", "pos_tol", "rot_tol"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"IKParams.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_iters < 1:
            raise ValueError(f"IKParams.max_iters must be >= 1, got {self.max_iters}")
        if not 0 < self.collision_gain <= 1:
            raise ValueError(
                f"IKParams.collision_gain must be in (0, 1], got {self.collision_gain}"
            )
        if self.collision_detection_distance <= self.collision_min_distance:
            raise ValueError("IKParams.collision_detection_distance must exceed min_distance")


class ActiveCollisionLimit(mink.CollisionAvoidanceLimit):
    """mink's collision limit with two changes.

    - Only the rows of pairs within detection distance are passed on: mink returns one row
      per candidate pair (about 300 here), most with an infinite bound.
    - The bound is a displacement: mink 1.3.0 writes gain * (d - d_min) / dt, a velocity,
      while the QP variable (and every other limit's bound) is the displacement dq = v dt;
      with dt = 0.02 s that lets a step close 50 times the gap. Multiplied by dt here, so one
      step closes at most `gain` of the gap to d_min.
    """

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> Any:
        c = super().compute_qp_inequalities(configuration, dt)
        if c.G is None or c.h is None:
            return c
        active = np.isfinite(c.h)
        if not active.any():
            return mink.Constraint()
        return mink.Constraint(G=c.G[active], h=c.h[active] * dt)


class IKTasks(NamedTuple):
    """The task set: built once, only targets change afterwards."""

    wrists: tuple[mink.FrameTask, mink.FrameTask]  # left, right
    posture: mink.PostureTask
    damping: mink.DampingTask
    limits: list[mink.Limit]
    constraints: list[mink.Task]  # holds legs and waist

    @property
    def objective(self) -> list[mink.Task]:
        return [*self.wrists, self.posture, self.damping]


class IKResult(NamedTuple):
    q_arm: np.ndarray  # (14,) UPPER order [rad]
    pos_err: np.ndarray  # (2,) wrist position error, left, right [m]
    rot_err: np.ndarray  # (2,) wrist rotation error [rad]
    iters: int
    converged: bool  # both wrists within pos_tol / rot_tol


def nominal_q(ik: IKModel) -> np.ndarray:
    """The default standing pose as a full IK configuration (nq,)."""
    q = np.zeros(ik.model.nq)
    q[ik.body_qpos] = robot.DEFAULT_POSE
    return q


def collision_pairs(ik: IKModel) -> list[tuple[list[int], list[int]]]:
    """Each arm (hand + forearm) against pelvis/torso/thighs, and left arm against right."""
    left, right = (list(g) for g in ik.arm_geoms)
    body = list(ik.body_geoms)
    return [(left, body), (right, body), (left, right)]


def make_tasks(ik: IKModel, p: IKParams) -> IKTasks:
    """Build every task and limit once (pure: no bus, no state beyond mink's objects)."""
    m = ik.model
    wrists = tuple(
        mink.FrameTask(
            m.body(b).name,
            "body",
            position_cost=p.position_cost,
            orientation_cost=p.orientation_cost,
            lm_damping=p.lm_damping,
        )
        for b in ik.wrist_body
    )
    posture = mink.PostureTask(m, cost=p.posture_cost)
    posture.set_target(nominal_q(ik))
    arm_joints = robot.BODY_JOINTS[robot.UPPER]
    limits: list[mink.Limit] = [
        mink.ConfigurationLimit(m),
        mink.VelocityLimit(m, {name: p.velocity_limit for name in arm_joints}),
    ]
    if p.collision:
        limits.append(
            ActiveCollisionLimit(
                m,
                collision_pairs(ik),
                gain=p.collision_gain,
                minimum_distance_from_collisions=p.collision_min_distance,
                collision_detection_distance=p.collision_detection_distance,
            )
        )
    freeze = mink.DofFreezingTask(m, dof_indices=[int(d) for d in ik.frozen_dof])
    return IKTasks(
        wrists=(wrists[0], wrists[1]),
        posture=posture,
        damping=mink.DampingTask(m, cost=p.damping_cost),
        limits=limits,
        constraints=[freeze],
    )


def set_wrist_targets(tasks: IKTasks, pos: np.ndarray, quat: np.ndarray) -> None:
    """Set both wrist targets: pos (2, 3) [m], quat (2, 4) unit w x y z, in the robot frame."""
    for task, p, q in zip(tasks.wrists, pos, quat, strict=True):
        task.set_target(mink.SE3(np.concatenate([q, p])))


def wrist_errors(
    conf: mink.Configuration, ik: IKModel, pos: np.ndarray, rot: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and rotation [rad] error of each wrist against targets pos (2, 3) and
    rot: (2, 4) quaternions w x y z or (2, 3, 3) rotation matrices."""
    body = list(ik.wrist_body)
    pe = np.linalg.norm(conf.data.xpos[body] - pos, axis=1)
    r_cur = conf.data.xmat[body].reshape(2, 3, 3)
    r_tgt = rot if rot.ndim == 3 else quat_to_mat(rot)
    cos = (np.einsum("kij,kij->k", r_tgt, r_cur) - 1.0) / 2.0
    return pe, np.arccos(np.clip(cos, -1.0, 1.0))


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    """(k, 4) unit w x y z -> (k, 3, 3) rotation matrices."""
    w, x, y, z = quat.T
    return np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)


def _targets(tasks: IKTasks) -> tuple[np.ndarray, np.ndarray]:
    poses = [t.transform_target_to_world for t in tasks.wrists]
    if any(p is None for p in poses):
        raise mink.TargetNotSet("IK wrist targets")
    wxyz_xyz = np.array([p.wxyz_xyz for p in poses if p is not None])
    return wxyz_xyz[:, 4:], wxyz_xyz[:, :4]


def arm_velocity(conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams) -> np.ndarray:
    """One differential-IK step: the joint velocity (nv,) [rad/s], zero on legs and waist.

    Same answer as mink.solve_ik(..., constraints=tasks.constraints) (the DofFreezingTask),
    computed on the 14 arm columns only: the frozen dofs are eliminated from mink's QP rather
    than held by 15 equality rows, which halves the QP time.
    """
    problem = mink.build_ik(conf, tasks.objective, p.dt, damping=1e-9, limits=tasks.limits)
    a = ik.arm_dof
    H, c = problem.P[np.ix_(a, a)], problem.q[a]
    G, h = problem.G, problem.h
    if G is not None and h is not None:
        keep = np.any(G[:, a] != 0.0, axis=1)
        G, h = G[keep][:, a], h[keep]
    x = qpsolvers.solve_qp(H, c, G, h, solver=p.solver)
    if x is None or not np.all(np.isfinite(x)):
        raise mink.NoSolutionFound(p.solver)
    v = np.zeros(ik.model.nv)
    v[a] = x / p.dt
    return v


def solve(conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams) -> IKResult:
    """Run up to p.max_iters differential-IK steps from conf's current configuration.

    conf is integrated in place (legs and waist stay exactly where they were). Raises
    mink.NoSolutionFound if the QP fails (the caller holds its last output).
    """
    pos, quat = _targets(tasks)
    iters = 0
    rot = quat_to_mat(quat)
    pe, re = wrist_errors(conf, ik, pos, rot)
    while iters < p.max_iters and not (pe.max() <= p.pos_tol and re.max() <= p.rot_tol):
        conf.integrate_inplace(arm_velocity(conf, ik, tasks, p), p.dt)
        iters += 1
        pe, re = wrist_errors(conf, ik, pos, rot)
    q_arm = conf.q[ik.body_qpos[robot.UPPER]].copy()
    converged = bool(pe.max() <= p.pos_tol and re.max() <= p.rot_tol)
    return IKResult(q_arm, pe, re, iters, converged)
