"""DexPilot hand retargeting (dex-retargeting) on the project's generated hand URDF.

    rt = HandRetargeter("left", DexPilotParams())
    q6 = rt.retarget(keypoints)      # (21, 3) wrist frame [m] -> (6,) HAND_ACTUATORS order

The URDF comes from `common.g1.hand_urdf.hand_urdf` (same links as the sim's MJCF),
written to a cache directory. The optimizer is dex-retargeting's `DexPilotOptimizer`
(vectors wrist->tip and tip->tip of thumb, index, middle, ring, little; thumb-finger
vectors shorter than `project_dist` are pulled to ~0 so pinches close). Its objective is
evaluated here in numpy (`FastDexPilot`), the same loss and gradient as the library's torch
code, to meet a 5 ms budget; nlopt SLSQP warm-starts from the previous solution.
"""

from __future__ import annotations

import hashlib
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import nlopt
import numpy as np
import pinocchio as pin
from dex_retargeting.kinematics_adaptor import MimicJointKinematicAdaptor
from dex_retargeting.optimizer import DexPilotOptimizer
from dex_retargeting.robot_wrapper import RobotWrapper

from common import robot
from common.g1.hand import HandParams
from common.g1.hand_urdf import hand_urdf

log = logging.getLogger("htd.retarget")

#: DexPilot's finger order (thumb first: the projected pinch vectors are thumb-finger).
TIP_FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclass(frozen=True)
class DexPilotParams:
    """scaling: robot / human hand size, applied to the human vectors (not the projected
    pinch ones). project_dist / escape_dist [m]: a human thumb-finger distance below the first
    switches that vector to "pinch" until it exceeds the second. huber_delta [m]: loss knee.
    norm_delta: pull towards the previous solution. max_evals: nlopt evaluations per solve;
    ftol_abs: nlopt stopping tolerance on the loss."""

    scaling: float = 1.0
    project_dist: float = 0.03
    escape_dist: float = 0.05
    eta1: float = 1e-4
    eta2: float = 3e-2
    huber_delta: float = 0.03
    norm_delta: float = 4e-3
    max_evals: int = 60
    ftol_abs: float = 1e-6

    def __post_init__(self) -> None:
        if not 0.2 <= self.scaling <= 5.0:
            raise ValueError(f"DexPilotParams.scaling must be in [0.2, 5], got {self.scaling}")
        if not 0 < self.project_dist < self.escape_dist:
            raise ValueError("DexPilotParams needs 0 < project_dist < escape_dist")
        if self.max_evals < 1 or self.huber_delta <= 0 or self.ftol_abs <= 0:
            raise ValueError("DexPilotParams: max_evals >= 1, huber_delta > 0, ftol_abs > 0")


def write_urdf(side: str, params: HandParams | None = None, cache_dir: Path | None = None) -> Path:
    """Write the generated hand URDF to `cache_dir` (default: a temp dir); returns its path."""
    text = hand_urdf(side, params)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    folder = cache_dir or Path(tempfile.gettempdir()) / "htd_retarget"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{side}_hand_{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def mimic_adaptor(wrapper: RobotWrapper, side: str, targets: list[str]) -> Any:
    """Couplings of common.robot, chains flattened (thumb_4 follows thumb_2 directly:
    dex-retargeting applies each mimic once, from its source's value)."""
    ratio = {f: (leader, r) for f, leader, r in robot.HAND_COUPLINGS}
    mimic, source, mult = [], [], []
    for follower in ratio:
        leader, r = ratio[follower]
        while leader in ratio:
            leader, r2 = ratio[leader]
            r *= r2
        mimic.append(f"{side}_hand_{follower}_joint")
        source.append(f"{side}_hand_{leader}_joint")
        mult.append(r)
    return MimicJointKinematicAdaptor(wrapper, targets, source, mimic, mult, [0.0] * len(mult))


class FastDexPilot(DexPilotOptimizer):  # type: ignore[misc]
    """dex-retargeting's DexPilotOptimizer with its loss and gradient in numpy.

    Same projection rule, weights, Huber loss and gradient (incl. the pull towards the
    previous solution) as the library; the returned loss also includes that pull's value,
    which the library leaves out of the value but keeps in the gradient.
    """

    def get_objective_function(
        self, target_vector: np.ndarray, fixed_qpos: np.ndarray, last_qpos: np.ndarray
    ) -> Any:
        weight, ref = self._weights_and_reference(target_vector)
        m, d = self.robot.model, self.robot.data
        frames = list(self.computed_link_indices)
        o_idx, t_idx = self.origin_link_indices.numpy(), self.task_link_indices.numpy()
        qpos = np.zeros(self.num_joints)
        qpos[self.idx_pin2fixed] = fixed_qpos
        beta, n_vec, last = self.huber_loss.beta, len(ref), np.asarray(last_qpos, np.float64)

        def objective(x: np.ndarray, grad: np.ndarray) -> float:
            qpos[self.idx_pin2target] = x
            if self.adaptor is not None:
                qpos[:] = self.adaptor.forward_qpos(qpos)
            pin.computeJointJacobians(m, d, qpos)
            pin.updateFramePlacements(m, d)
            pos = np.array([d.oMf[f].translation for f in frames])
            diff = pos[t_idx] - pos[o_idx] - ref
            dist = np.linalg.norm(diff, axis=1)
            small = dist < beta
            huber = np.where(small, 0.5 * dist**2 / beta, dist - 0.5 * beta)
            reg = self.norm_delta * float(np.sum((x - last) ** 2))
            if grad.size > 0:
                dl = np.where(small, dist / beta, 1.0) * weight / n_vec
                g_vec = diff * (dl / np.maximum(dist, 1e-12))[:, None]
                g_pos = np.zeros_like(pos)
                np.add.at(g_pos, t_idx, g_vec)
                np.add.at(g_pos, o_idx, -g_vec)
                jac = np.stack(
                    [pin.getFrameJacobian(m, d, f, pin.LOCAL_WORLD_ALIGNED)[:3] for f in frames]
                )
                jac = self.adaptor.backward_jacobian(jac) if self.adaptor else jac
                grad[:] = np.einsum("li,lij->j", g_pos, jac) + 2 * self.norm_delta * (x - last)
            return float(np.sum(huber * weight) / n_vec) + reg

        return objective

    def _weights_and_reference(self, target_vector: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The library's projection update, weights and reference vectors (verbatim logic)."""
        n_proj, n_s2 = len(self.projected), len(self.s2_project_index_task)
        n_s1 = n_proj - n_s2
        dist = np.linalg.norm(target_vector[:n_proj], axis=1)
        self.projected[:n_s1][dist[:n_s1] < self.project_dist] = True
        self.projected[:n_s1][dist[:n_s1] > self.escape_dist] = False
        s2 = np.logical_and(
            self.projected[:n_s1][self.s2_project_index_origin],
            self.projected[:n_s1][self.s2_project_index_task],
        )
        self.projected[n_s1:n_proj] = np.logical_and(s2, dist[n_s1:n_proj] <= 0.03)
        high = np.array([200.0] * n_s1 + [400.0] * n_s2)
        weight = np.where(self.projected, high, 1.0)
        weight = np.concatenate([weight, np.full(self.num_fingers, n_proj + self.num_fingers)])
        normal = target_vector * self.scaling
        projected = target_vector[:n_proj] / (dist[:, None] + 1e-6) * self.projected_dist[:, None]
        ref = np.where(self.projected[:, None], projected, normal[:n_proj])
        return weight, np.concatenate([ref, normal[n_proj:]]).astype(np.float64)


class HandRetargeter:
    """One hand: human keypoints (21, 3) in the wrist frame -> 6 actuator targets [rad]."""

    def __init__(
        self,
        side: str,
        params: DexPilotParams | None = None,
        hand: HandParams | None = None,
        cache_dir: Path | None = None,
    ) -> None:
        self.side, self.params = side, params or DexPilotParams()
        p = self.params
        self.wrapper = RobotWrapper(str(write_urdf(side, hand, cache_dir)))
        targets = [f"{side}_hand_{j}_joint" for j in robot.HAND_ACT_JOINTS]
        self.opt = FastDexPilot(
            self.wrapper,
            targets,
            [f"{side}_hand_{f}_tip" for f in TIP_FINGERS],
            f"{side}_hand_palm_link",
            huber_delta=p.huber_delta,
            norm_delta=p.norm_delta,
            project_dist=p.project_dist,
            escape_dist=p.escape_dist,
            eta1=p.eta1,
            eta2=p.eta2,
            scaling=p.scaling,
        )
        self.opt.set_kinematic_adaptor(mimic_adaptor(self.wrapper, side, targets))
        self.limits = np.array(robot.HAND_ACT_RANGE)  # HAND_ACT_JOINTS order = actuator order
        self.opt.opt.set_lower_bounds(self.limits[:, 0].tolist())
        self.opt.opt.set_upper_bounds(self.limits[:, 1].tolist())
        self.opt.opt.set_ftol_abs(p.ftol_abs)
        self.opt.opt.set_maxeval(p.max_evals)
        self.origin, self.task = self.opt.target_link_human_indices
        self.failures = 0
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the pinch state (hand open)."""
        self.q = self.limits[:, 0].copy()
        self.opt.projected[:] = False

    def vectors(self, keypoints: np.ndarray) -> np.ndarray:
        """DexPilot's input: (15, 3) tip-to-tip then wrist-to-tip human vectors [m]."""
        return np.asarray(keypoints[self.task] - keypoints[self.origin], np.float64)

    def retarget(self, keypoints: np.ndarray) -> np.ndarray:
        """(21, 3) keypoints [m] -> (6,) actuator targets, HAND_ACTUATORS order [rad].

        Raises ValueError for a wrong shape or non-finite keypoints. An optimizer failure
        keeps the previous solution (counted in `failures`).
        """
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (21, 3) or not np.all(np.isfinite(kp)):
            raise ValueError(f"keypoints must be finite (21, 3), got shape {kp.shape}")
        fn = self.opt.get_objective_function(self.vectors(kp), np.zeros(0), self.q)
        self.opt.opt.set_min_objective(fn)
        try:
            x = np.asarray(self.opt.opt.optimize(self.q.tolist()), np.float64)
        except (RuntimeError, ValueError, nlopt.RoundoffLimited) as e:
            self.failures += 1
            log.debug("DexPilot %s: %s; keeping the previous solution", self.side, e)
            return self.q.copy()
        if np.all(np.isfinite(x)):
            self.q = np.clip(x, self.limits[:, 0], self.limits[:, 1])
        return self.q.copy()

    def joint_values(self, q6: np.ndarray) -> dict[str, float]:
        """The 12 hand joint values (HAND_JOINTS_ONE names) of actuator targets q6."""
        out = {j: float(v) for j, v in zip(robot.HAND_ACT_JOINTS, q6, strict=True)}
        for follower, leader, ratio in robot.HAND_COUPLINGS:
            out[follower] = ratio * out[leader]
        return {j: out[j] for j in robot.HAND_JOINTS_ONE}


def low_pass(prev: np.ndarray, new: np.ndarray, alpha: float) -> np.ndarray:
    """First-order low-pass: prev + alpha * (new - prev); alpha = 1 passes `new` through."""
    return np.asarray(prev + alpha * (np.asarray(new) - prev), np.float64)
