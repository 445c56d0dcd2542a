"""The `model` backend: whole-body differential IK + quasi-static torque feed-forward + DCM
balance feedback, all on the shared MuJoCo model, no training.

Each 50 Hz tick:

1. IK (mink, daqp): a reference configuration `q_ref` (free base + 29 joints, the arms set
   to their measured angles and frozen) is moved one velocity-limited step towards: both
   feet at their anchored stance poses, the torso orientation (commanded roll/pitch/yaw in
   the feet heading frame), the torso height, the centre of mass over the sole midpoint, and
   a posture regulariser.
2. Balance: the measured COM and COM velocity give the divergent component of motion
   xi = c + c'/omega; the desired centre of pressure is p = c_ref + (1 + k)(xi - c_ref),
   clipped to the support polygon; it is split between the feet (closer foot carries more).
3. Feed-forward: the joint torques that hold the robot against gravity with those foot
   forces, tau = g(q) - sum_i J_i(q, p_i)^T f_i, on the measured configuration q
   (`ff_measured`; else on q_ref), become position offsets tau / kp, because the sim
   tracks targets with a PD of stiffness kp (DESIGN §4b). Target = q_ref + tau / kp, plus
   kd / kp * dq_ref (`lead_velocity`), which cancels the PD's damping of the reference's
   own motion.
4. A slow integrator on the measured torso roll/pitch/yaw and height removes the remaining
   steady-state error (PD sag the model does not predict).
5. Limits: joint ranges and speeds, and the pelvis tilt from upright (`max_pelvis_tilt`;
   the torso's large pitch and roll commands are shared between the waist and the pelvis,
   and a pelvis past ~75 deg is a fall by DESIGN's definition, however balanced).
6. The foot anchors (the IK's foot targets, the support polygon, the COM target and the
   stance heading) follow the measured feet with time constant `reanchor_s` while a foot
   lies flat on the floor, so that a foot that slipped is not dragged back and the COM is
   kept over where the feet are, not where they were at reset.

The torso command is tracked in the pelvis heading frame (the metric's frame, metrics.py),
after a command filter (rate limits; optional acceleration limits).

Velocity commands are ignored and counted (`velocity_ignored`): this backend does not walk
(docs/lbc.md says what was tried).
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from common import robot
from common.commands import Command
from common.g1.lbc_model import LBCModel, build_lbc_model, foot_pose, set_state
from common.spatial import heading, mat_from_xyz, quat_to_mat, rot_z, torso_rpy

from .backend import Proprio
from .model_config import ModelBackendConfig

GRAVITY = 9.81
_LOWER_KP = np.array(robot.BODY_KP[robot.LOWER])
_LOWER_KD = np.array(robot.BODY_KD[robot.LOWER])
_LOWER_EFFORT = np.array(robot.BODY_EFFORT_LIMIT[robot.LOWER])


def filter_command(x: np.ndarray, v: np.ndarray, target: np.ndarray, v_max: np.ndarray,
                   a_max: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One step of the command filter, per component: towards `target` at most `v_max` fast;
    where `a_max` > 0 also with at most `a_max` acceleration, braking in time to stop on
    the target (a trapezoidal velocity profile), else at constant speed. Returns (x, v)."""
    target = np.where(np.isfinite(target), target, x)  # a NaN target holds, never sticks
    err = target - x
    limited = a_max > 0
    a = np.where(limited, a_max, 0.0)
    # the most speed that still stops on the target, braking by a * dt per step (discrete
    # form of sqrt(2 a |err|): distance v^2 / 2a + v dt / 2)
    v_stop = np.sqrt((a * dt / 2) ** 2 + 2 * a * np.abs(err)) - a * dt / 2
    v_want = np.where(limited, np.sign(err) * np.minimum(v_max, v_stop),
                      np.clip(err / dt, -v_max, v_max))  # fmt: skip
    dv = np.where(limited, a_max * dt, np.inf)
    v = v + np.clip(v_want - v, -dv, dv)
    step = v * dt
    # land on the target exactly: when this step would reach it, moving towards it, and
    # slowly enough to stop (with an acceleration limit); else brake (and overshoot) as usual
    toward = np.sign(step) == np.sign(err)
    slow = ~limited | (np.abs(v) <= 2 * np.where(limited, a_max, 0.0) * dt)
    done = (np.abs(err) < 1e-9) | ((np.abs(err) <= np.abs(step)) & toward & slow)
    return np.where(done, target, x + step), np.where(done, 0.0, v)


class _HeightTask(mink.Task):
    """Height (world z) of a body's origin."""

    k = 1

    def __init__(self, body: int, cost: float) -> None:
        super().__init__(cost=np.array([cost]), gain=1.0, lm_damping=0.0)
        self.body = body
        self.target = 0.0

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        return np.array([configuration.data.xpos[self.body, 2] - self.target])

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        m, d = configuration.model, configuration.data
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jacp, None, self.body)
        return jacp[2:3]


class _HeadingTask(mink.Task):
    """Heading (yaw of the x axis in the horizontal plane) of a body."""

    k = 1

    def __init__(self, body: int, cost: float) -> None:
        super().__init__(cost=np.array([cost]), gain=1.0, lm_damping=0.0)
        self.body = body
        self.target = 0.0

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        rot = configuration.data.xmat[self.body].reshape(3, 3)
        err = heading(rot) - self.target
        return np.array([(err + np.pi) % (2 * np.pi) - np.pi])

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        m, d = configuration.model, configuration.data
        jacr = np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, None, jacr, self.body)
        x = d.xmat[self.body].reshape(3, 3)[:, 0]
        dx = np.cross(jacr.T, x).T  # d(x)/dq = omega x x
        return ((x[0] * dx[1] - x[1] * dx[0]) / max(x[0] ** 2 + x[1] ** 2, 1e-6))[None]


class _TiltLimit(mink.Limit):
    """Body `body`'s tilt from upright at most `max_tilt` [rad]: with z the body's z axis in
    the world, d(z_z) = ((z x e_z)^T J_rot) dq, so z_z + that >= cos(max_tilt), approached
    at rate `gain` (as mink's configuration limit)."""

    def __init__(self, model: mujoco.MjModel, body: int, max_tilt: float, gain: float = 0.5):
        self.model, self.body, self.gain = model, body, gain
        self.cos_max = float(np.cos(max_tilt))
        self._jr = np.zeros((3, model.nv))

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.limits.Constraint:
        del dt
        d = configuration.data
        z = d.xmat[self.body].reshape(3, 3)[:, 2]
        mujoco.mj_jacBody(self.model, d, None, self._jr, self.body)
        a = np.cross(z, np.array([0.0, 0.0, 1.0])) @ self._jr
        return mink.limits.Constraint(G=-a[None, :],
                                      h=np.array([self.gain * (z[2] - self.cos_max)]))  # fmt: skip


class ModelBasedLBC:
    """Model-based whole-body controller (see the module docstring)."""

    name = "model"

    def __init__(self, cfg: ModelBackendConfig | None = None, lm: LBCModel | None = None):
        self.cfg = cfg or ModelBackendConfig()
        self.lm = lm or build_lbc_model()
        m = self.lm.model
        self.conf = mink.Configuration(m)
        self.dm = mujoco.MjData(m)  # measured state
        self.dd = mujoco.MjData(m)  # reference state, zero velocity (feed-forward)
        self._build_tasks()
        self.velocity_ignored = 0
        self.ik_failures = 0
        self.governed = 0
        jr = self.lm.model.jnt_range[[self.lm.model.joint(n).id for n in robot.BODY_JOINTS]]
        self._arm_range = (jr[robot.UPPER, 0] + 1e-4, jr[robot.UPPER, 1] - 1e-4)
        self.q_ref: np.ndarray | None = None

    # -- setup ---------------------------------------------------------------------------

    def _build_tasks(self) -> None:
        c, lm, m = self.cfg, self.lm, self.lm.model
        self.feet_tasks = [
            mink.FrameTask(m.body(f.body).name, "body", c.foot_cost, c.foot_cost) for f in lm.feet
        ]
        self.torso_task = mink.FrameTask("torso_link", "body", 0.0, c.torso_cost)
        self.height_task = _HeightTask(lm.torso, c.height_cost)
        self.heading_task = _HeadingTask(lm.pelvis, c.heading_cost)
        self.com_task = mink.ComTask(cost=np.array([c.com_cost, c.com_cost, 0.0]))
        cost = np.zeros(m.nv)
        cost[lm.body_dof[:12]] = c.posture_cost
        cost[lm.body_dof[12:15]] = c.waist_posture_cost
        self.posture_task = mink.PostureTask(m, cost=cost)
        q0 = np.zeros(m.nq)
        q0[3] = 1.0
        q0[lm.body_qpos] = robot.DEFAULT_POSE
        self.posture_task.set_target(q0)
        arm_dofs = lm.body_dof[robot.UPPER].tolist()
        self.constraints = [mink.DofFreezingTask(m, dof_indices=arm_dofs)]
        lower = {robot.BODY_JOINTS[i]: c.max_joint_vel for i in range(robot.N_LOWER)}
        self.limits = [mink.ConfigurationLimit(m), mink.VelocityLimit(m, lower)]
        if c.max_pelvis_tilt > 0:
            self.limits.append(_TiltLimit(m, lm.pelvis, c.max_pelvis_tilt))
        self.pelvis_task = mink.FrameTask("pelvis", "body", 0.0, c.pelvis_upright_cost)
        self.tasks = [*self.feet_tasks, self.pelvis_task, self.torso_task, self.height_task,
                      self.heading_task, self.com_task, self.posture_task]  # fmt: skip

    # -- Backend -------------------------------------------------------------------------

    def reset(self, p: Proprio) -> None:
        lm, m = self.lm, self.lm.model
        self._measure(p)
        self.q_ref = self.dm.qpos.copy()
        self.anchors = []
        for side in (0, 1):
            pos, rot = foot_pose(lm, self.dm, side)
            self.anchors.append((np.array([pos[0], pos[1], 0.0]), rot_z(heading(rot))))
        self._set_anchors()
        rpy = torso_rpy(p.base_quat, p.torso_quat)
        self.cmd_f = np.array([self.dm.xpos[lm.torso, 2], *rpy])  # height, roll, pitch, yaw
        self.cmd_v = np.zeros(4)
        self.i_h = 0.0
        self.i_rot = np.zeros(3)
        self.last = np.array(self.q_ref[lm.body_qpos[robot.LOWER]])
        self.v_ref = np.zeros(m.nv)  # the reference's velocity over the last tick
        del m

    def act(self, cmd: Command, p: Proprio) -> np.ndarray:
        if self.q_ref is None:
            self.reset(p)
        if cmd.moving:
            self.velocity_ignored += 1
        self._measure(p)
        if self.cfg.reanchor_s > 0:
            self._follow_feet()
        self._track_command(cmd, p)
        self._solve_ik(p)
        tau = self._feedforward() if self.cfg.feedforward else np.zeros(robot.N_LOWER)
        assert self.q_ref is not None
        q_lower = self.q_ref[self.lm.body_qpos[robot.LOWER]]
        if self.cfg.lead_velocity:
            tau = tau + _LOWER_KD * self.v_ref[self.lm.body_dof[robot.LOWER]]
        target = q_lower + np.clip(tau, -_LOWER_EFFORT, _LOWER_EFFORT) / _LOWER_KP
        self.last = target
        return target

    def detail(self) -> str:
        return (
            f"model: velocity ignored {self.velocity_ignored} governed {self.governed} "
            f"ik failures {self.ik_failures}"
        )

    # -- pieces --------------------------------------------------------------------------

    def _measure(self, p: Proprio) -> None:
        lm, m, d = self.lm, self.lm.model, self.dm
        set_state(lm, d, p.q, p.base_pos, p.base_quat)
        d.qvel[0:3] = p.base_lin_vel
        d.qvel[3:6] = p.base_ang_vel
        d.qvel[lm.body_dof] = p.dq
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_subtreeVel(m, d)

    def _set_anchors(self) -> None:
        """Foot task targets and the stance heading `yaw0` from `anchors` (flat floor z = 0)."""
        for side, (pos, flat) in enumerate(self.anchors):
            body_pos = pos - flat @ self.lm.feet[side].sole
            self.feet_tasks[side].set_target(
                mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(flat), body_pos)
            )
        self.yaw0 = float(np.arctan2(*(self._heading_vec()[::-1])))

    def _follow_feet(self) -> None:
        """Move each anchor a step towards its measured foot, when that foot lies flat on the
        floor (tilt below `reanchor_tilt`, sole below `reanchor_z`): a foot that slipped stays
        where it slipped to instead of being dragged back."""
        c = self.cfg
        a = min(1.0, c.dt / c.reanchor_s)
        for side in (0, 1):
            pos, rot = foot_pose(self.lm, self.dm, side)
            if pos[2] > c.reanchor_z or rot[2, 2] < np.cos(c.reanchor_tilt):
                continue
            a_pos, a_rot = self.anchors[side]
            d_yaw = (heading(rot) - heading(a_rot) + np.pi) % (2 * np.pi) - np.pi
            new = a_pos + a * np.array([pos[0] - a_pos[0], pos[1] - a_pos[1], 0.0])
            self.anchors[side] = (new, rot_z(heading(a_rot) + a * d_yaw))
        self._set_anchors()

    def _heading_vec(self) -> np.ndarray:
        r = self.anchors[0][1] + self.anchors[1][1]
        return r[:2, 0]

    def _track_command(self, cmd: Command, p: Proprio) -> None:
        """Filter the command (`filter_command`); integrate the measured torso height and
        orientation error (the latter as a rotation vector in the world frame, which stays
        well-defined near pitch = pi/2 where the Euler angles do not)."""
        c = self.cfg
        want = self._govern(np.array([cmd.height, cmd.roll, cmd.pitch, cmd.yaw]))
        v_max = np.array([c.height_rate, c.angle_rate, c.angle_rate, c.yaw_rate])
        acc = np.array([c.height_acc, c.angle_acc, c.angle_acc, c.yaw_acc])
        self.cmd_f, self.cmd_v = filter_command(self.cmd_f, self.cmd_v, want, v_max, acc, c.dt)
        if np.any(np.abs(want - self.cmd_f) > 1e-6):
            return  # integrate only once the command has settled
        h_meas = self.dm.xpos[self.lm.torso, 2]
        self.i_h = float(np.clip(self.i_h + c.ki_height * c.dt * (self.cmd_f[0] - h_meas),
                                 -c.i_height_max, c.i_height_max))  # fmt: skip
        r_t = self._torso_target(np.zeros(3), self._frame_yaw(self.dm))
        r_m = quat_to_mat(p.torso_quat)
        err = mink.SO3.from_matrix(r_t @ r_m.T).log()
        i_rot = self.i_rot + c.ki_angle * c.dt * err
        n = float(np.linalg.norm(i_rot))
        self.i_rot = i_rot * min(1.0, c.i_angle_max / max(n, 1e-9))

    def _govern(self, want: np.ndarray) -> np.ndarray:
        """Narrow roll and raise the pitch's lower bound at low heights (to +0.15 rad, a
        forward lean, at 0.35 m), where the full range tips the robot over (the ankle range
        no longer lets the COM follow); counted in `governed`."""
        c = self.cfg
        s = float(np.clip((want[0] - c.govern_h[0]) / (c.govern_h[1] - c.govern_h[0]), 0, 1))
        roll_max = c.govern_roll[0] + s * (c.govern_roll[1] - c.govern_roll[0])
        pitch_min = c.govern_pitch[0] + s * (c.govern_pitch[1] - c.govern_pitch[0])
        out = want.copy()
        out[1] = np.clip(want[1], -roll_max, roll_max)
        out[2] = max(want[2], pitch_min)
        if np.any(out != want):
            self.governed += 1
        return out

    def _frame_yaw(self, d: mujoco.MjData) -> float:
        """Yaw of the frame the torso command is given in: the pelvis heading of `d` (the
        metric's frame, spatial.torso_rpy) when `pelvis_frame`, else the feet heading."""
        if not self.cfg.pelvis_frame:
            return float(self.yaw0)
        return float(heading(d.xmat[self.lm.pelvis].reshape(3, 3)))

    def _torso_target(self, correction: np.ndarray, frame_yaw: float) -> np.ndarray:
        """World rotation of the torso target: the command in the heading frame `frame_yaw`,
        pre-rotated by the integrator's world-frame `correction` (rotation vector)."""
        _, roll, pitch, yaw = self.cmd_f
        rot = rot_z(frame_yaw) @ mat_from_xyz(roll, pitch, yaw)
        return mink.SO3.exp(correction).as_matrix() @ rot

    def _solve_ik(self, p: Proprio) -> None:
        lm, c = self.lm, self.cfg
        assert self.q_ref is not None
        q = self.q_ref.copy()
        q[lm.body_qpos[robot.UPPER]] = np.clip(p.q[robot.UPPER], *self._arm_range)
        self.conf.update(q)
        h = self.cmd_f[0] + self.i_h
        rot = self._torso_target(self.i_rot, self._frame_yaw(self.conf.data))
        self.heading_task.target = self.yaw0
        self.pelvis_task.set_target(
            mink.SE3.from_rotation_and_translation(
                mink.SO3.from_matrix(rot_z(self.yaw0)), np.zeros(3)
            )
        )
        self.torso_task.set_target(
            mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), np.zeros(3))
        )
        self.height_task.target = float(h)
        mid = (self.anchors[0][0] + self.anchors[1][0]) / 2
        fwd = np.array([np.cos(self.yaw0), np.sin(self.yaw0), 0.0])
        self.com_task.set_target(mid + c.com_offset_x * fwd)
        try:
            v = mink.solve_ik(self.conf, self.tasks, c.dt, "daqp", damping=1e-3,
                              limits=self.limits, constraints=self.constraints)  # fmt: skip
        except mink.NoSolutionFound:
            self.ik_failures += 1  # hold the reference of the last tick
            self.v_ref[:] = 0.0
            return
        self.v_ref = v
        self.conf.integrate_inplace(v, c.dt)
        self.q_ref = self.conf.q.copy()

    def _feedforward(self) -> np.ndarray:
        """Lower-joint torques holding the measured posture (`ff_measured`, else q_ref) with
        the balance-feedback foot forces, [N m]; the DCM law's c_ref is q_ref's COM."""
        lm, m, d, c = self.lm, self.lm.model, self.dd, self.cfg
        assert self.q_ref is not None
        d.qpos[:] = self.q_ref
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        c_ref = d.subtree_com[0].copy()
        if c.ff_measured:
            d.qpos[:] = self.dm.qpos
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        bias = np.zeros(m.nv)
        mujoco.mj_rne(m, d, 0, bias)
        c_meas, v_meas = self.dm.subtree_com[0], self.dm.subtree_linvel[0]
        omega = np.sqrt(GRAVITY / max(c_ref[2], 0.2))
        xi = c_meas[:2] + v_meas[:2] / omega
        cop = c_ref[:2] + (1.0 + c.dcm_gain) * (xi - c_ref[:2])
        forces = self._split(cop, lm.mass * GRAVITY, lm.mass * omega**2 * (c_meas[:2] - cop))
        tau = bias.copy()
        jacp = np.zeros((3, m.nv))
        for side, (point, f) in enumerate(forces):
            mujoco.mj_jac(m, d, jacp, None, point, lm.feet[side].body)
            tau -= jacp.T @ f
        return tau[lm.body_dof[robot.LOWER]]

    def _split(
        self, cop: np.ndarray, fz: float, fxy: np.ndarray
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Foot forces (world point, world force) realising the total force at `cop`."""
        a, b = self.anchors[0][0][:2], self.anchors[1][0][:2]
        ab = b - a
        t = float(np.clip((cop - a) @ ab / (ab @ ab), 0.0, 1.0))
        off = cop - (a + t * ab)
        out = []
        for side, share in ((0, 1.0 - t), (1, t)):
            centre, rot = self.anchors[side]
            half = self.lm.feet[side].half - self.cfg.cop_margin
            local = np.clip(rot[:2, :2].T @ off, -half, half)
            point = centre + np.array([*(rot[:2, :2] @ local), 0.0])
            out.append((point, share * np.array([fxy[0], fxy[1], fz])))
        return out
