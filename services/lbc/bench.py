"""LBC tracking benchmark: `htd bench lbc --json [--backend model|rl] [--ranges]`.

Several free-base robots (Physics instances, split over worker processes) run the LBC at
50 Hz over 200 Hz physics for a fixed number of steps. Commands are drawn uniformly from the
command ranges (DESIGN §5) and redrawn every `resample_s`; the arms follow smooth random
trajectories (minimum-jerk between random waypoints inside the joint limits). Metrics are
those of `metrics.py`, averaged over every step and robot (as in the paper); a robot that
falls is counted, reset and continues. The default 8 robots x 4000 steps (80 s each, 160
segments, ~1 min here) rather than many short runs: falls build up over an episode (the
stance degrades as feet slip), so 20 s episodes hide most of them (docs/lbc.md).

`--ranges` adds the paper's stable-range sweep (`ranges.py`).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from typing import Any, NamedTuple

import numpy as np

from common import robot
from common.commands import HIGH, LOW, Command, sample_command
from common.config import ConfigError, parse_overrides
from training.lbc.arm_motion import ArmTrajectory

from .backend import Proprio
from .metrics import METRICS, Accumulator
from .rig import STEPS_PER_TICK, free_base_sim, lbc_model, make_backend, model_config, sim_errors


class BenchArgs(NamedTuple):
    backend: str
    checkpoint: str
    env_ids: tuple[int, ...]
    steps: int
    resample_steps: int
    seed: int
    velocity: str  # "sample" or "zero"
    arm_fraction: float
    model: dict[str, Any] = {}  # ModelBackendConfig overrides (model backend only)


def _draw_command(rng: np.random.Generator, velocity: str) -> Command:
    c = sample_command(rng, LOW, HIGH)
    return c._replace(vx=0.0, vy=0.0, wz=0.0) if velocity == "zero" else c


def _run_envs(args: BenchArgs) -> dict[str, Any]:
    lm = lbc_model(args.backend)
    acc, settled = Accumulator(), Accumulator()
    falls, t_ctrl, n_ctrl = 0, 0.0, 0
    for env in args.env_ids:
        rng = np.random.default_rng([args.seed, env])
        sim = free_base_sim()
        sim.reset(int(rng.integers(1 << 31)))
        lbc = make_backend(args.backend, args.checkpoint, lm, args.model)
        arms = ArmTrajectory(rng, sim.index.body_ctrl_range[robot.UPPER], args.arm_fraction)
        lbc.reset(Proprio.from_sim(sim.state()))
        cmd = _draw_command(rng, args.velocity)
        since = 0
        for k in range(args.steps):
            if k and k % args.resample_steps == 0:
                cmd, since = _draw_command(rng, args.velocity), 0
            s = sim.state()
            t0 = time.perf_counter()
            q = lbc.act(cmd, Proprio.from_sim(s))
            t_ctrl += time.perf_counter() - t0
            n_ctrl += 1
            sim.set_targets(lower=q, upper=arms(k * 0.02))
            for _ in range(STEPS_PER_TICK):
                sim.step()
            s = sim.state()
            if s.fallen or not s.healthy:
                falls += 1
                sim.reset(int(rng.integers(1 << 31)))
                lbc.reset(Proprio.from_sim(sim.state()))
                continue
            e = sim_errors(sim, s, cmd)
            acc.add(e)
            since += 1
            if since > 50:  # 1 s after each new command
                settled.add(e)
        sim.close()
    return {"acc": acc, "settled": settled, "falls": falls, "t_ctrl": t_ctrl, "n_ctrl": n_ctrl}


def run_bench(
    backend: str = "model",
    envs: int = 8,
    steps: int = 4000,
    resample_s: float = 4.0,
    seed: int = 0,
    workers: int = 2,
    checkpoint: str = "",
    velocity: str = "sample",
    arm_fraction: float = 0.25,
    model: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the benchmark; returns the metrics (means over steps and robots) and counts.

    velocity: "sample" draws vx, vy, wz from their ranges like the other fields; "zero"
    holds them at 0. fall_rate = falls per commanded segment (envs * steps / resample).
    """
    if velocity not in ("sample", "zero"):
        raise ValueError(f"velocity {velocity!r}; valid: 'sample', 'zero'")
    resample = max(1, round(resample_s * 50))
    ids = list(range(envs))
    chunks = [tuple(ids[i::workers]) for i in range(min(workers, envs))]
    model = dict(model or {})
    model_config(model)  # a mistake stops here, not in every worker
    jobs = [BenchArgs(backend, checkpoint, c, steps, resample, seed, velocity, arm_fraction,
                      model) for c in chunks]  # fmt: skip
    t0 = time.perf_counter()
    if len(jobs) == 1:
        results = [_run_envs(jobs[0])]
    else:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            results = pool.map(_run_envs, jobs)
    acc, settled = Accumulator(), Accumulator()
    for r in results:
        for mine, theirs in ((acc, r["acc"]), (settled, r["settled"])):
            mine.n += theirs.n
            mine._sum += theirs._sum
            mine._sq += theirs._sq
    falls = sum(r["falls"] for r in results)
    n_ctrl = sum(r["n_ctrl"] for r in results)
    out: dict[str, Any] = {"backend": backend, "envs": envs, "steps": steps}
    out |= {k: round(v, 4) for k, v in acc.mean().items()}
    out["fall_rate"] = round(falls / max(1, envs * steps / resample), 4)
    out["falls"] = falls
    out["std"] = {k: round(v, 4) for k, v in acc.std().items()}
    out["settled"] = {k: round(v, 4) for k, v in settled.mean().items()}
    out["velocity"] = velocity
    out["resample_s"] = resample_s
    if model:
        out["model"] = model
    out["control_ms"] = round(1e3 * sum(r["t_ctrl"] for r in results) / max(1, n_ctrl), 3)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    assert set(METRICS) <= set(out)
    return out


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("model", "rl"), default="model")
    p.add_argument("--checkpoint", default="")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument(
        "--steps",
        type=int,
        default=4000,
        help="50 Hz steps per robot (80 s: falls build up over long episodes)",
    )
    p.add_argument("--resample-s", type=float, default=4.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--velocity", choices=("sample", "zero"), default="sample")
    p.add_argument("--arm-fraction", type=float, default=0.25)
    p.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                   help="a model backend setting (ModelBackendConfig), e.g. yaw_rate=1.5; "
                   "repeatable (as `htd up ... --set lbc.model.KEY=VALUE`)")  # fmt: skip
    p.add_argument("--ranges", action="store_true", help="add the stable-range sweep")
    p.add_argument("--range-step-h", type=float, default=0.025, help="[m]")
    p.add_argument("--range-step-angle", type=float, default=0.05, help="[rad]")
    p.add_argument("--range-hold-s", type=float, default=2.0, help="each value held [s]")
    p.add_argument("--range-window-s", type=float, default=1.0, help="error window [s]")
    p.add_argument("--range-tol-h", type=float, default=0.03, help="[m]")
    p.add_argument("--range-tol-angle", type=float, default=0.1, help="[rad]")


def bench(a: argparse.Namespace) -> dict[str, Any]:
    """`run_bench` (and with --ranges `sweep_ranges`) of the options; a wrong option
    raises ConfigError before anything runs."""
    if a.backend == "rl" and not a.checkpoint:
        raise ConfigError("--backend rl needs --checkpoint DIR")
    for name in ("range_step_h", "range_step_angle", "range_tol_h", "range_tol_angle"):
        if getattr(a, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')}: {getattr(a, name)}; must be > 0")
    if not 0.02 <= a.range_window_s <= a.range_hold_s:
        hold = f"--range-hold-s = {a.range_hold_s}"
        raise ConfigError(f"--range-window-s: {a.range_window_s}; must be in [0.02, {hold}] "
                          "(one 50 Hz tick at least)")  # fmt: skip
    model = parse_overrides(a.model)
    model_config(model)
    res = run_bench(a.backend, a.envs, a.steps, a.resample_s, a.seed, a.workers, a.checkpoint,
                    a.velocity, a.arm_fraction, model)  # fmt: skip
    if a.ranges:
        from .ranges import sweep_ranges

        res |= sweep_ranges(a.backend, a.checkpoint, a.workers, a.arm_fraction, a.seed,
                            step_h=a.range_step_h, step_angle=a.range_step_angle,
                            hold_s=a.range_hold_s, window_s=a.range_window_s,
                            tol_h=a.range_tol_h, tol_angle=a.range_tol_angle,
                            model=model)  # fmt: skip
    return res
