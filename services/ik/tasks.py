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
legs and waist are held exactly: the solver moves only the 14 arm dofs.

The task set is mink's (tasks.objective, tasks.limits, tasks.constraints: mink.solve_ik with
them is the reference). Each iteration builds the same QP directly on the 14 arm columns
(`arm_step`: the frozen dofs' displacement is zero, so their columns drop out; the
DofFreezingTask is then implied) and solves it with daqp, joint and velocity limits as
simple bounds; the wrist errors come with the objective.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import daqp
import mink
import mujoco
import numpy as np
import qpsolvers

from common import robot
from common.spatial import quat_to_mat

from .model import IKModel

try:
    from mink.lie import _lie_ops_c as _lie  # mink's C SE(3) ops (what its FrameTask uses)
except ImportError:  # pragma: no cover
    _lie = None  # type: ignore[assignment]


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
    """The task set: built once, only targets change afterwards (`qp` reads the weights,
    limits and collision pairs from the mink objects at make_tasks; targets and task costs
    and gains are read at every solve)."""

    wrists: tuple[mink.FrameTask, mink.FrameTask]  # left, right
    posture: mink.PostureTask
    damping: mink.DampingTask
    limits: list[mink.Limit]
    constraints: list[mink.Task]  # holds legs and waist
    qp: ArmQP  # the reduced QP's fixed data (built from the above)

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
        qp=ArmQP(ik, limits),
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


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    if len(idx) and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class ArmQP:
    """The reduced QP's fixed data, read once from the mink task set (see `arm_step`).

    Arm dof addresses, the joint-limit and velocity-limit box, and for the collision limit:
    the candidate geom pairs (mink's list), their bounding-sphere radii, and which arm dofs
    move each body (the point Jacobians are assembled from joint axes, vectorised over pairs).
    """

    def __init__(self, ik: IKModel, limits: list[mink.Limit]) -> None:
        m = ik.model
        self.dof = ik.arm_dof.copy()
        self.qpos = m.jnt_qposadr[m.dof_jntid[self.dof]].copy()
        # the same addresses as slices (views, cheaper than fancy indexing) when contiguous
        self.dof_cols, self.qpos_cols = _as_slice(self.dof), _as_slice(self.qpos)
        self.jnt = m.dof_jntid[self.dof].copy()
        if not np.all(m.jnt_type[self.jnt] == mujoco.mjtJoint.mjJNT_HINGE):
            raise ValueError("ArmQP: the arm joints must be hinges")
        n = len(self.dof)
        self.lower, self.upper = np.full(n, -np.inf), np.full(n, np.inf)
        self.limit_gain = 1.0
        self.step_max = np.full(n, np.inf)  # velocity limit [rad/s]; times dt per iteration
        self.collision: ActiveCollisionLimit | None = None
        for limit in limits:
            if isinstance(limit, ActiveCollisionLimit):
                self.collision = limit
            elif isinstance(limit, mink.ConfigurationLimit):
                on = np.isin(self.dof, limit.indices)
                self.lower[on] = limit.lower[self.qpos[on]]
                self.upper[on] = limit.upper[self.qpos[on]]
                self.limit_gain = limit.gain
            elif isinstance(limit, mink.VelocityLimit):
                where = {int(d): k for k, d in enumerate(limit.indices)}
                for k, d in enumerate(self.dof):
                    if int(d) in where:
                        self.step_max[k] = min(self.step_max[k], limit.limit[where[int(d)]])
            else:
                raise TypeError(f"ArmQP: unsupported limit {type(limit).__name__}")
        # chain[b, k]: arm dof k moves body b
        self.chain = np.zeros((m.nbody, n))
        for b in range(m.nbody):
            a = b
            while a > 0:
                self.chain[b, np.flatnonzero(m.dof_bodyid[self.dof] == a)] = 1.0
                a = m.body_parentid[a]
        c = self.collision
        pairs = np.array(c.geom_id_pairs if c is not None else [], dtype=int).reshape(-1, 2)
        self.pair_g1, self.pair_g2 = pairs[:, 0].copy(), pairs[:, 1].copy()
        self.pair_b1, self.pair_b2 = m.geom_bodyid[self.pair_g1], m.geom_bodyid[self.pair_g2]
        # -(J(p2) - J(p1)) masks: the arm dofs that move geom 2's body minus geom 1's, negated
        self.pair_chain = self.chain[self.pair_b1] - self.chain[self.pair_b2]
        bound = m.geom_rbound[self.pair_g1] + m.geom_rbound[self.pair_g2]
        unbounded = (m.geom_rbound[self.pair_g1] <= 0) | (m.geom_rbound[self.pair_g2] <= 0)
        bound[unbounded] = np.inf  # never culled
        if c is not None:
            bound += c.collision_detection_distance
        self.pair_bound_sq = bound * bound
        self.g1, self.g2 = self.pair_g1.tolist(), self.pair_g2.tolist()
        # scratch
        self.jac = np.zeros((6, m.nv))
        self.fromto_buf = np.zeros((len(pairs), 6))
        self.dist_buf = np.zeros(len(pairs))
        self.no_rows = (np.zeros((0, n)), np.zeros(0))
        self.bupper = np.zeros(n + len(pairs))
        self.blower = np.full(n + len(pairs), -1e30)
        self.sense = np.zeros(n + len(pairs), dtype=np.intc)


def _frame_residual(
    task: mink.FrameTask, data: mujoco.MjData, model: mujoco.MjModel, body: int, qp: ArmQP
) -> tuple[np.ndarray, np.ndarray, float, float, float]:
    """mink FrameTask's weighted residual (W, e, mu) on the arm columns only, and the
    frame's position [m] and rotation [rad] error."""
    target = task.transform_target_to_world
    if target is None:
        raise mink.TargetNotSet("IK wrist targets")
    xmat, xpos = data.xmat[body], data.xpos[body]
    jac = qp.jac
    mujoco.mj_jacBody(model, data, jac[:3], jac[3:], body)
    tgt = target.wxyz_xyz
    if _lie is not None:
        frame = _lie.xmat_xpos_to_wxyz_xyz(xmat, xpos)
        error = _lie.se3_rminus(tgt, frame)
        jlog = _lie.se3_jlog(_lie.se3_inverse_multiply(tgt, frame))
        adjoint = _lie.se3_rotation_adjoint_from_xmat(xmat)  # world-aligned -> body frame
    else:  # pragma: no cover - mink without its C extension
        rot = mink.SO3.from_matrix(xmat.reshape(3, 3))
        cur = mink.SE3.from_rotation_and_translation(rot, xpos.copy())
        error = target.minus(cur)
        jlog = (target.inverse() @ cur).jlog()
        adjoint = mink.SE3.from_rotation(rot.inverse()).adjoint()
    weighted_error = task.cost * (-task.gain * error)
    # mink: cost * (-jlog @ (adjoint @ J)), with J cut to the arm columns
    weighted_jac = ((-task.cost[:, None] * jlog) @ adjoint) @ jac[:, qp.dof_cols]
    mu = task.lm_damping * float(weighted_error @ weighted_error)
    dp = xpos - tgt[4:]
    # the rotation part of the SE(3) log is the relative rotation's axis * angle
    return weighted_jac, weighted_error, mu, math.sqrt(dp @ dp), math.sqrt(error[3:] @ error[3:])


_CROSS_A, _CROSS_B = [1, 2, 0], [2, 0, 1]
#: solvers called directly (the rest through qpsolvers)
_DIRECT_SOLVERS = frozenset({"daqp"})


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) arrays (np.cross costs more at this size)."""
    return a[:, _CROSS_A] * b[:, _CROSS_B] - a[:, _CROSS_B] * b[:, _CROSS_A]


def _collision_rows(
    data: mujoco.MjData, model: mujoco.MjModel, qp: ArmQP, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """ActiveCollisionLimit's rows (G, h) on the arm columns, as mink computes them.

    Same bounding-sphere broad phase and mj_geomDistance narrow phase as mink. The row of a
    pair with witness points p1, p2 and normal n = (p2 - p1) / |p2 - p1| is
    -sign * n . (J(p2) - J(p1)); for arm joint j (axis a_j through x_j) that is
    n . (a_j x (p - x_j)) = a_j . (p x n) - (a_j x x_j) . n, the same for p1 and p2 (p2 - p1
    is along n), so J(p2) - J(p1) only differs in which joints move which body. Assembled
    for all pairs at once instead of two mj_jac calls per pair.
    """
    c = qp.collision
    if c is None or not qp.g1:
        return qp.no_rows
    xpos = data.geom_xpos
    diff = xpos[qp.pair_g1] - xpos[qp.pair_g2]
    near = np.flatnonzero(np.einsum("ij,ij->i", diff, diff) <= qp.pair_bound_sq).tolist()
    if not near:
        return qp.no_rows
    distmax = c.collision_detection_distance
    g1, g2, ft, dist = qp.g1, qp.g2, qp.fromto_buf, qp.dist_buf
    geom_distance = mujoco.mj_geomDistance
    hit: list[int] = []
    for k in near:
        d = geom_distance(model, data, g1[k], g2[k], distmax, ft[len(hit)])
        if abs(d - distmax) >= 1e-12:  # mink's test: distmax means out of range
            dist[len(hit)] = d
            hit.append(k)
    k_hit = len(hit)
    if not k_hit:
        return qp.no_rows
    d = dist[:k_hit]
    pts = ft[:k_hit]
    normal = pts[:, 3:] - pts[:, :3]
    norm = np.sqrt(np.einsum("ij,ij->i", normal, normal))
    if norm.min() < mujoco.mjMINVAL:  # mju_normalize3 makes a zero vector (1, 0, 0)
        normal[norm < mujoco.mjMINVAL] = (1.0, 0.0, 0.0)
        norm[norm < mujoco.mjMINVAL] = 1.0
    normal /= norm[:, None]
    n_arm = len(qp.jnt)
    # one cross product for the joints' moments a_j x x_j and the pairs' p1 x n
    crossed = _cross(
        np.concatenate([data.xaxis[qp.jnt], pts[:, :3]]),
        np.concatenate([data.xanchor[qp.jnt], normal]),
    )
    lines = np.concatenate([data.xaxis[qp.jnt], -crossed[:n_arm]], axis=1)  # (n, 6)
    wrench = np.concatenate([crossed[n_arm:], normal], axis=1)  # (k, 6)
    G = (wrench @ lines.T) * qp.pair_chain[hit]  # pair_chain: -(chain[b2] - chain[b1])
    if d.min() < 0.0:  # mink: sign +1 for penetrating pairs
        G[d < 0.0] *= -1.0
    d_min = c.minimum_distance_from_collisions
    # mink's gain * (d - d_min) / dt (0 within d_min) + relaxation, times dt: a displacement
    h = np.maximum(d - d_min, 0.0) * c.gain + c.bound_relaxation * dt
    keep = np.any(G, axis=1)
    if not keep.all():
        return G[keep], h[keep]
    return G, h


def _objective(
    conf: mink.Configuration, ik: IKModel, tasks: IKTasks
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """mink's QP objective (H, c) on the arm columns, and the wrists' position and rotation
    errors (2,) at conf (no extra forward kinematics)."""
    qp, model, data = tasks.qp, ik.model, conf.data
    (W0, e0, mu0, pe0, re0), (W1, e1, mu1, pe1, re1) = (
        _frame_residual(task, data, model, body, qp)
        for task, body in zip(tasks.wrists, ik.wrist_body, strict=True)
    )
    W = np.concatenate((W0, W1))
    H = W.T @ W
    c = -(np.concatenate((e0, e1)) @ W)
    mu = 1e-9 + mu0 + mu1  # 1e-9: the global damping given to mink.build_ik
    q = data.qpos
    for task in (tasks.posture, tasks.damping):  # J = I: diagonal cost^2, error q - q*
        cost = task.cost[qp.dof]
        H.flat[:: len(qp.dof) + 1] += cost * cost
        if task.gain != 0.0:
            target = task.target_q
            if target is None:
                raise mink.TargetNotSet(type(task).__name__)
            # hinge joints: mj_differentiatePos(q*, q) is q - q*
            c += task.gain * cost * cost * (q[qp.qpos_cols] - target[qp.qpos_cols])
            if task.lm_damping:
                we = task.cost * task.gain * (q - target)
                mu += task.lm_damping * float(we @ we)
    H.flat[:: len(qp.dof) + 1] += mu
    return H, c, np.array([pe0, pe1]), np.array([re0, re1])


def _qp_step(
    conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams, H: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Solve the arm QP with objective (H, c) and the limits at conf: dq (14,) [rad]."""
    qp, data = tasks.qp, conf.data
    q_arm = data.qpos[qp.qpos_cols]
    G, h = _collision_rows(data, ik.model, qp, p.dt)
    n, k = len(qp.dof), len(h)
    bupper, blower = qp.bupper[: n + k], qp.blower[: n + k]
    g = qp.limit_gain
    step = qp.step_max * p.dt  # mink's VelocityLimit: |dq| <= v_max dt
    np.minimum(g * (qp.upper - q_arm), step, out=bupper[:n])
    np.maximum(g * (qp.lower - q_arm), -step, out=blower[:n])
    bupper[n:] = h
    if p.solver in _DIRECT_SOLVERS:  # daqp: simple bounds first, then the general rows
        x, _, exitflag, _ = daqp.solve(H, c, G, bupper, blower, qp.sense[: n + k])
        ok = exitflag > 0
    else:
        x = qpsolvers.solve_qp(H, c, G, h, lb=blower[:n], ub=bupper[:n], solver=p.solver)
        ok = x is not None
    if not ok or not np.all(np.isfinite(x)):
        raise mink.NoSolutionFound(p.solver)
    return np.asarray(x)


def arm_step(conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams) -> np.ndarray:
    """One differential-IK step on the arm dofs: the displacement dq (14,) [rad].

    The QP that mink.build_ik assembles from tasks.objective and tasks.limits, restricted
    to the 14 arm columns (the legs and waist are held: their displacement is zero), built
    directly in that space: joint and velocity limits as simple bounds, collision rows as
    general inequalities; daqp is called directly, other solvers through qpsolvers.
    """
    H, c, _, _ = _objective(conf, ik, tasks)
    return _qp_step(conf, ik, tasks, p, H, c)


def arm_velocity(conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams) -> np.ndarray:
    """One differential-IK step: the joint velocity (nv,) [rad/s], zero on legs and waist.

    Same answer as mink.solve_ik(..., constraints=tasks.constraints) (the DofFreezingTask),
    computed on the 14 arm columns only (`arm_step`): the frozen dofs are eliminated from
    the QP rather than held by 15 equality rows.
    """
    v = np.zeros(ik.model.nv)
    v[ik.arm_dof] = arm_step(conf, ik, tasks, p) / p.dt
    return v


def solve(conf: mink.Configuration, ik: IKModel, tasks: IKTasks, p: IKParams) -> IKResult:
    """Run up to p.max_iters differential-IK steps from conf's current configuration.

    conf is integrated in place (legs and waist stay exactly where they were). Raises
    mink.NoSolutionFound if the QP fails (the caller holds its last output).
    """
    qpos = tasks.qp.qpos_cols
    iters = 0
    while True:
        H, c, pe, re = _objective(conf, ik, tasks)  # the errors come with the objective
        converged = bool(pe.max() <= p.pos_tol and re.max() <= p.rot_tol)
        if converged or iters >= p.max_iters:
            break
        conf.data.qpos[qpos] += _qp_step(conf, ik, tasks, p, H, c)  # hinges: q + dq
        conf.update()
        iters += 1
    q_arm = conf.q[ik.body_qpos[robot.UPPER]].copy()
    return IKResult(q_arm, pe, re, iters, converged)
