"""LBC stable-range sweep: `python -m services.lbc.bench --json --ranges`.

The paper's stable-range sweep (`sweep_ranges`): one dimension at a time
(torso height h, roll, pitch, yaw), the others at NEUTRAL with zero velocity. One fresh
robot per dimension and direction (8 in all, over the worker pool), arms moving as in the
tracking bench (`ArmTrajectory`).
The command starts at the nominal value and steps outwards by `step_h` [m] / `step_angle`
[rad] up to `SWEEP_LIMITS` (wider than the command ranges; the bench calls the backend
directly, so nothing clamps the command, and the backend's own rate limiter and governor
act as they would), each value held `hold_s`. A hold fails when the robot falls or goes
unhealthy at any tick, or when that dimension's error (`step_errors`: E_h, E_roll, E_pitch,
E_yaw) averaged over the last `window_s` of the hold exceeds `tol_h` / `tol_angle`. The
sweep stops at the first failing hold; the stable bound is the last value that passed
(None when even the nominal hold fails). The first hold is the nominal value itself (it
also lets the robot settle from the reset pose). Pitch is measured as the intrinsic XYZ
Euler pitch, which lies in [-pi/2, pi/2], so a command above pi/2 + tol_angle cannot pass.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Sequence
from typing import Any, Final, NamedTuple

import numpy as np

from common import robot
from common.commands import NEUTRAL
from common.spatial import torso_rpy
from training.lbc.arm_motion import ArmTrajectory

from .backend import Proprio
from .metrics import METRICS
from .rig import STEPS_PER_TICK, free_base_sim, lbc_model, make_backend, sim_errors

#: Swept dimension -> (Command field, its error in StepErrors).
SWEEP_DIMS: Final = {
    "h": ("height", "E_h"), "roll": ("roll", "E_roll"), "pitch": ("pitch", "E_pitch"),
    "yaw": ("yaw", "E_yaw"),
}  # fmt: skip
#: How far each sweep goes (lo, hi), [m] / [rad]: beyond the command ranges of DESIGN §5.
#: (yaw stops short of +-pi, where the wrapped yaw error would become ambiguous.)
SWEEP_LIMITS: Final = {"h": (0.2, 0.9), "roll": (-1.0, 1.0), "pitch": (-1.2, 1.8),
                       "yaw": (-3.0, 3.0)}  # fmt: skip


class Hold(NamedTuple):
    """One held command value of a sweep. error: the swept dimension's mean error over the
    last `window_s` of the hold, [m] or [rad], None after a fall; why: "" when it passed,
    else "fall", "unhealthy" or "error" (error > tolerance); reached: the measured value of
    the dimension (torso height or torso_rpy angle) over the same window, None after a fall."""

    value: float
    ok: bool
    error: float | None
    why: str
    reached: float | None = None


class SweepArgs(NamedTuple):
    backend: str
    checkpoint: str
    dim: str  # a key of SWEEP_DIMS
    limit: float  # last value to try, [m] or [rad]
    step: float
    hold_s: float
    window_s: float
    tol: float
    arm_fraction: float
    seed: int
    model: dict[str, Any] = {}  # ModelBackendConfig overrides (bench `--model`)


def hold_values(nominal: float, limit: float, step: float) -> list[float]:
    """nominal, nominal +- step, ... towards `limit`, ending exactly at it (last step shorter)."""
    if step <= 0:
        raise ValueError(f"sweep step {step} must be > 0")
    span = limit - nominal
    n = int(np.ceil(abs(span) / step - 1e-9))
    return [nominal + float(np.sign(span)) * min(k * step, abs(span)) for k in range(n + 1)]


def judge_hold(value: float, window: Sequence[float], fell: str, tol: float,
               reached: float | None = None) -> Hold:  # fmt: skip
    """Pass/fail of one hold from its window errors; `fell` = "fall"/"unhealthy" or ""."""
    if fell:
        return Hold(value, False, None, fell)
    err = float(np.mean(window))
    return Hold(value, err <= tol, err, "" if err <= tol else "error", reached)


def stable_bound(holds: Sequence[Hold]) -> float | None:
    """The last value that passed before the first failing hold; None if the first failed."""
    bound = None
    for h in holds:
        if not h.ok:
            break
        bound = h.value
    return bound


def _measured(sim: Any, s: Any, dim: str) -> float:
    """The swept dimension's measured value: torso height [m] or torso_rpy angle [rad]."""
    if dim == "h":
        return float(sim.data.xpos[sim.index.torso_body, 2])
    return torso_rpy(s.base_quat, s.torso_quat)[("roll", "pitch", "yaw").index(dim)]


def _sweep_one(a: SweepArgs) -> list[Hold]:
    """Run one robot outwards along one dimension until the first failing hold."""
    field, metric = SWEEP_DIMS[a.dim]
    m = METRICS.index(metric)
    nominal = getattr(NEUTRAL, field)
    rng = np.random.default_rng([a.seed, *map(ord, a.dim), int(a.limit > nominal)])
    sim = free_base_sim()
    sim.reset(int(rng.integers(1 << 31)))
    lbc = make_backend(a.backend, a.checkpoint, lbc_model(a.backend), a.model)
    arms = ArmTrajectory(rng, sim.index.body_ctrl_range[robot.UPPER], a.arm_fraction)
    lbc.reset(Proprio.from_sim(sim.state()))
    ticks, window = round(a.hold_s * 50), max(1, round(a.window_s * 50))
    holds: list[Hold] = []
    k = 0
    for v in hold_values(nominal, a.limit, a.step):
        cmd = NEUTRAL._replace(**{field: v})
        errs: list[float] = []
        seen: list[float] = []
        fell = ""
        for i in range(ticks):
            q = lbc.act(cmd, Proprio.from_sim(sim.state()))
            sim.set_targets(lower=q, upper=arms(k * 0.02))
            k += 1
            for _ in range(STEPS_PER_TICK):
                sim.step()
            s = sim.state()
            if s.fallen or not s.healthy:
                fell = "unhealthy" if not s.healthy else "fall"
                break
            if i >= ticks - window:
                errs.append(sim_errors(sim, s, cmd)[m])
                seen.append(_measured(sim, s, a.dim))
        holds.append(judge_hold(v, errs, fell, a.tol, float(np.mean(seen)) if seen else None))
        if not holds[-1].ok:
            break
    sim.close()
    return holds


def _r(x: float | None) -> float | None:
    return None if x is None else round(x, 4)


def sweep_ranges(
    backend: str = "model",
    checkpoint: str = "",
    workers: int = 2,
    arm_fraction: float = 0.25,
    seed: int = 0,
    dims: Sequence[str] = tuple(SWEEP_DIMS),
    step_h: float = 0.025,
    step_angle: float = 0.05,
    hold_s: float = 2.0,
    window_s: float = 1.0,
    tol_h: float = 0.03,
    tol_angle: float = 0.1,
    limits: dict[str, tuple[float, float]] | None = None,
    model: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The stable range of each dimension in `dims` (see the module docstring); `model`:
    ModelBackendConfig overrides for the model backend.

    Returns {"ranges": {dim: [lo, hi]}, "ranges_detail": {"<dim>_lo"|"<dim>_hi": {"bound",
    "reached" (measured at the bound), "stop" (the failing value, None if the limit
    passed), "why" ("fall", "unhealthy", "error" or "limit"), "error" (at the stop, or at the
    limit), "holds"}}, "ranges_protocol": the parameters, "ranges_wall_s"}. Steps and
    tolerances in [m] (h) and [rad] (angles).
    """
    lim = SWEEP_LIMITS | (limits or {})
    bad = [d for d in dims if d not in SWEEP_DIMS]
    if bad:
        raise ValueError(f"sweep dims {bad}; valid: {', '.join(SWEEP_DIMS)}")
    for d in dims:
        nominal = getattr(NEUTRAL, SWEEP_DIMS[d][0])
        if not lim[d][0] < nominal < lim[d][1]:
            raise ValueError(
                f"sweep limits {d}: {lim[d]}; must be (lo, hi) with lo < {nominal} < hi"
            )
    if not 0 < window_s <= hold_s:
        raise ValueError(f"window_s {window_s} must be in (0, hold_s = {hold_s}]")
    jobs = [SweepArgs(backend, checkpoint, d, lim[d][i], step_h if d == "h" else step_angle,
                      hold_s, window_s, tol_h if d == "h" else tol_angle, arm_fraction, seed,
                      dict(model or {}))
            for d in dims for i in (0, 1)]  # fmt: skip
    t0 = time.perf_counter()
    results = _run_sweeps(jobs, workers)
    out: dict[str, Any] = {"ranges": {}, "ranges_detail": {}}
    for a, holds in zip(jobs, results, strict=True):
        side = "lo" if a.limit < getattr(NEUTRAL, SWEEP_DIMS[a.dim][0]) else "hi"
        bound, last = _r(stable_bound(holds)), holds[-1]
        passed = holds if last.ok else holds[:-1]  # a sweep stops at its first failure
        out["ranges"].setdefault(a.dim, []).append(bound)
        out["ranges_detail"][f"{a.dim}_{side}"] = {
            "bound": bound, "reached": _r(passed[-1].reached) if passed else None,
            "stop": None if last.ok else _r(last.value),
            "why": last.why or "limit", "error": _r(last.error), "holds": len(holds),
        }  # fmt: skip
    out["ranges_protocol"] = {
        "step_h": step_h, "step_angle": step_angle, "hold_s": hold_s, "window_s": window_s,
        "tol_h": tol_h, "tol_angle": tol_angle, "arm_fraction": arm_fraction,
        "limits": {d: list(lim[d]) for d in dims},
    }  # fmt: skip
    out["ranges_wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def _run_sweeps(jobs: list[SweepArgs], workers: int) -> list[list[Hold]]:
    """`_sweep_one` of every job, in job order; the longest sweeps start first."""

    def n_holds(a: SweepArgs) -> int:
        return len(hold_values(getattr(NEUTRAL, SWEEP_DIMS[a.dim][0]), a.limit, a.step))

    order = sorted(range(len(jobs)), key=lambda j: -n_holds(jobs[j]))
    if workers <= 1:
        done = [_sweep_one(jobs[j]) for j in order]
    else:
        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            done = pool.map(_sweep_one, [jobs[j] for j in order], chunksize=1)
    by_job = dict(zip(order, done, strict=True))
    return [by_job[j] for j in range(len(jobs))]
