"""Inference latency of `model.act` at batch 1 (for the team's benchmark command)."""

from __future__ import annotations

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
