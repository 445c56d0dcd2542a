"""Inference latency of `model.act` at batch 1 (for the team's benchmark command)."""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch

from .config import preset
from .htd import HTD, example_obs


def bench_inference(
    preset_name: str,
    image_hw: tuple[int, int] = (60, 80),
    iters: int = 100,
    *,
    threads: int = 1,
    warmup: int = 10,
    fast: bool = True,
    backbone_bf16: bool | None = None,
    compile: bool = False,
    **overrides: Any,
) -> dict[str, float]:
    """p50/p99 of one batch-1 inference (ms) on CPU, and the parameter count (millions).

    fast=True times the deployment path, `infer.Actor` (what the policy service runs:
    TorchScript, bf16 backbone where the CPU has it, or as `backbone_bf16` says);
    fast=False times eager `model.act`. compile=True times torch.compile(model.action_chunks)
    instead (its first call compiles, ~70 s on 2 cores, and needs a C++ compiler).
    """
    from .infer import Actor

    cfg = preset(preset_name, image_hw=tuple(image_hw), **overrides)
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(0)
        model = HTD(cfg).eval()
        obs = example_obs(model)
        step: Any = model.act
        if compile:
            step = torch.compile(model.action_chunks)
        elif fast:
            step = Actor(model, backbone_bf16=backbone_bf16)
        times = []
        with torch.inference_mode():
            for i in range(warmup + iters):
                t0 = time.perf_counter()
                step(obs)
                if i >= warmup:
                    times.append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(prev)
    times.sort()
    return {
        "infer_ms_p50": times[len(times) // 2],
        "infer_ms_p99": times[min(len(times) - 1, round(0.99 * (len(times) - 1)))],
        "params_m": model.num_params() / 1e6,
    }


# -- `htd bench infer --json [--preset act]` ---------------------------------------------


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="htd")
    p.add_argument("--image-hw", type=int, nargs=2, default=(60, 80), metavar=("H", "W"))
    p.add_argument("--iters", type=int, default=100)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--eager", action="store_true", help="time eager model.act, not infer.Actor")
    p.add_argument("--compile", action="store_true", help="time torch.compile (slow first call)")


def bench(a: argparse.Namespace) -> dict[str, Any]:
    """`bench_inference` of the options, with the preset and thread count it ran with."""
    r = bench_inference(a.preset, tuple(a.image_hw), a.iters, threads=a.threads,
                        fast=not a.eager, compile=a.compile)  # fmt: skip
    return {"preset": a.preset, "image_hw": list(a.image_hw), "threads": a.threads,
            **{k: round(v, 3) for k, v in r.items()}}  # fmt: skip
