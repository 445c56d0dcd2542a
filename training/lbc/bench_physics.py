"""Training-env throughput: `htd bench lbc-physics --json [--physics warp] [--device cuda:0]
[--envs N] [--steps K] [--threads T]`.

Runs `LBCEnv.step` (physics, rewards, observations, resets; full randomization) with small
random actions for K control steps after one warm-up step (Warp compiles its kernels on
first use) and prints control steps per second over all robots, i.e. PPO samples per second
without the policy. Each control step is 4 physics steps at 200 Hz. `--threads`: the
MuJoCo engine's threads (`env.physics_threads`; 0 = all cores, the default); the output's
`physics_threads` is the count used, `torch_threads` torch's (unused here).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from common.config import ConfigError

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


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--physics", choices=PHYSICS, default="mujoco")
    p.add_argument("--device", default="cpu")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="mujoco physics threads (env.physics_threads; 0 = all cores)",
    )


def bench(a: argparse.Namespace) -> dict[str, object]:
    if a.envs < 1 or a.steps < 1:
        raise ConfigError(f"--envs {a.envs} --steps {a.steps}: both must be >= 1")
    if a.threads < 0:
        raise ConfigError(f"--threads {a.threads}: must be >= 0 (0 = all cores)")
    return run(a.physics, a.device, a.envs, a.steps, threads=a.threads)
