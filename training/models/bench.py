"""Inference latency of `model.act` at batch 1 (for the team's benchmark command)."""

from __future__ import annotations

import argparse
import time
from typing import Any

import torch

from .config import CAMERAS, FUTURE_FORCE, FUTURE_TACTILE, N_HANDS, PAD_MASK, TAXELS, preset
from .htd import HTD


def example_obs(model: HTD, batch: int = 1) -> dict[str, torch.Tensor]:
    """Random observations with the shapes `model` expects."""
    cfg = model.config
    dims = {"proprio_body": cfg.dim_body, "proprio_hand": cfg.dim_hand, "hand_force": cfg.dim_force}
    obs: dict[str, torch.Tensor] = {}
    for k in model.input_keys:
        if k in CAMERAS:
            obs[k] = torch.rand(batch, 3, *cfg.image_hw)
        elif k == "tactile":
            obs[k] = torch.rand(batch, N_HANDS, TAXELS)
        else:
            obs[k] = torch.randn(batch, dims[k])
    return obs


def example_batch(model: HTD, batch: int = 2, pad_last: int = 0) -> dict[str, torch.Tensor]:
    """Random observations and targets for every head of `model`; the last `pad_last`
    chunk steps of each sample are marked as padding."""
    cfg, H = model.config, model.config.horizon
    out = example_obs(model, batch)
    for k, n in cfg.action_dims.items():
        out[k] = torch.randn(batch, H, n)
    out[FUTURE_FORCE] = torch.randn(batch, H, cfg.dim_force)
    out[FUTURE_TACTILE] = torch.rand(batch, H, N_HANDS, TAXELS)
    mask = torch.zeros(batch, H, dtype=torch.bool)
    mask[:, H - pad_last :] = pad_last > 0
    out[PAD_MASK] = mask
    return out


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
