"""Training-env throughput: `python -m training.lbc.bench_physics --json [--physics warp]
[--device cuda:0] [--envs N] [--steps K] [--threads T]`.

Runs `LBCEnv.step` (physics, rewards, observations, resets; full randomization) with small
random actions for K control steps after one warm-up step (Warp compiles its kernels on
first use) and prints control steps per second over all robots, i.e. PPO samples per second
without the policy. Each control step is 4 physics steps at 200 Hz. `--threads`: the
MuJoCo engine's threads (`env.physics_threads`; 0 = all cores, the default); the output's
`physics_threads` is the count used, `torch_threads` torch's (unused here).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from .env import EnvConfig, LBCEnv
from .physics import PHYSICS


def run(physics: str, device: str, envs: int, steps: int, seed: int = 0,
        threads: int = 0) -> dict[str, object]:  # fmt: skip
    t0 = time.perf_counter()
    env = LBCEnv(EnvConfig(num_envs=envs, seed=seed, physics=physics, device=device,
                           physics_threads=threads))  # fmt: skip
    rng = np.random.default_rng(seed)
    env.step(rng.normal(scale=0.2, size=(envs, 15)))  # warm-up (kernel compile on warp)
    setup = time.perf_counter() - t0
    t_phys, t1 = 0.0, time.perf_counter()
    step = env.physics.step

    def timed(*a: object) -> None:
        nonlocal t_phys
        t = time.perf_counter()
        step(*a)  # type: ignore[arg-type]
        t_phys += time.perf_counter() - t

    env.physics.step = timed  # type: ignore[method-assign, assignment]
    for _ in range(steps):
        env.step(rng.normal(scale=0.2, size=(envs, 15)))
    wall = time.perf_counter() - t1
    return {"physics": physics, "device": device, "envs": envs, "steps": steps,
            "steps_per_s": round(envs * steps / wall, 1),
            "physics_share": round(t_phys / wall, 3), "setup_s": round(setup, 1),
            "physics_threads": getattr(env.physics, "threads", None),
            "torch_threads": torch.get_num_threads()}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.lbc.bench_physics", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--physics", choices=PHYSICS, default="mujoco")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="mujoco physics threads (env.physics_threads; 0 = all cores)",
    )
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.envs < 1 or a.steps < 1:
        ap.error(f"--envs {a.envs} --steps {a.steps}: both must be >= 1")
    if a.threads < 0:
        ap.error(f"--threads {a.threads}: must be >= 0 (0 = all cores)")
    res = run(a.physics, a.device, a.envs, a.steps, threads=a.threads)
    print(json.dumps(res) if a.json else "\n".join(f"{k:>14}: {v}" for k, v in res.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
