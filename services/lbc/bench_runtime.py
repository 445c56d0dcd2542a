"""Student-policy latency at batch 1: PyTorch (as `rl.RLBackend.act` runs it) vs ONNX Runtime.

`htd bench lbc-runtime --json [--checkpoint DIR --runs 5 --calls 2000]`

Times one call per 50 Hz tick, observation (1, 160) float32 in, (15,) float64 out, on one
thread: torch with `torch.set_num_threads(1)` under `inference_mode` (what rl.py does) and
under `no_grad`, and an ONNX Runtime `InferenceSession` (as `rl.RLBackend` runs it) on the
checkpoint's `policy.onnx` (1 intra-op and 1 inter-op thread, CPU provider, all graph
optimisations). The runtimes take turns in blocks of `block` calls (the order rotated
every block), `runs` rounds of `calls` calls each, so load from other processes hits them
alike. Reported per runtime: wall time per call p50/p99 pooled over the rounds, the p50 of
each round, and `cpu_us`, this thread's CPU time per call (mean; it does not count time
the thread waited for a core, so it is the steadier number on a busy machine).
`max_abs_diff` compares each runtime's actions with torch no_grad on 256 random
observations; `onnx_over_torch` divides onnxruntime's figures by torch `inference_mode`'s.
Without `policy.onnx` in the checkpoint "onnxruntime" is null.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

DEFAULT_CHECKPOINT = "training/lbc/checkpoints/student"
Call = Callable[[np.ndarray], np.ndarray]  # (160,) float32 -> (15,) float64


def torch_calls(checkpoint: str) -> dict[str, Call]:
    """The student run as in rl.py (`inference_mode`) and under `no_grad`, on one thread."""
    import torch

    from training.lbc.student import load_student

    torch.set_num_threads(1)
    policy, _ = load_student(checkpoint)

    def no_grad(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy(torch.from_numpy(obs)[None])[0].numpy().astype(np.float64)

    def inference_mode(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return policy(torch.from_numpy(obs)[None])[0].numpy().astype(np.float64)

    return {"torch_no_grad": no_grad, "torch_inference_mode": inference_mode}


def onnx_call(checkpoint: str) -> Call | None:
    """An onnxruntime session on `policy.onnx`, one thread (as `rl.RLBackend` runs it);
    None without the file."""
    from training.lbc.infer import onnx_session

    sess = onnx_session(checkpoint, threads=1)
    if sess is None:
        return None
    run = sess.run

    def call(obs: np.ndarray) -> np.ndarray:
        out: np.ndarray = run(["action"], {"obs": obs[None]})[0][0]
        return out.astype(np.float64)

    return call


def time_calls(fn: Call, obs: np.ndarray, calls: int) -> tuple[np.ndarray, float]:
    """Per-call wall times [us] of `calls` calls cycling through the rows of `obs`, and the
    thread CPU time they took in all [us]."""
    out = np.empty(calls)
    clock = time.perf_counter_ns
    c0 = time.thread_time_ns()
    for i in range(calls):
        x = obs[i % len(obs)]
        t0 = clock()
        fn(x)
        out[i] = clock() - t0
    return out / 1e3, (time.thread_time_ns() - c0) / 1e3


def run_bench(checkpoint: str = DEFAULT_CHECKPOINT, runs: int = 5, calls: int = 2000,
              block: int = 100, seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """p50/p99 per-call latency [us] of each runtime, their ratio to torch, output diffs."""
    obs = np.random.default_rng(seed).standard_normal((256, 160)).astype(np.float32)
    fns: dict[str, Call] = torch_calls(checkpoint)
    ort_fn = onnx_call(checkpoint)
    if ort_fn is not None:
        fns["onnxruntime"] = ort_fn
    ref = np.stack([fns["torch_no_grad"](x) for x in obs])
    names = list(fns)
    for name in names:  # warm-up
        time_calls(fns[name], obs, 200)
    samples: dict[str, list[np.ndarray]] = {k: [] for k in fns}
    cpu = dict.fromkeys(fns, 0.0)
    for _ in range(runs):
        parts: dict[str, list[np.ndarray]] = {k: [] for k in fns}
        for b in range(-(-calls // block)):
            for name in names[b % len(names) :] + names[: b % len(names)]:
                t, c = time_calls(fns[name], obs, min(block, calls - b * block))
                parts[name].append(t)
                cpu[name] += c
        for name in names:
            samples[name].append(np.concatenate(parts[name]))
    out: dict[str, Any] = {"checkpoint": checkpoint, "runs": runs, "calls": calls,
                           "block": block}  # fmt: skip
    for name in ("torch_no_grad", "torch_inference_mode", "onnxruntime"):
        if name not in fns:
            out[name] = None
            continue
        t = np.concatenate(samples[name])
        diff = np.abs(np.stack([fns[name](x) for x in obs]) - ref).max()
        out[name] = {
            "p50_us": round(float(np.percentile(t, 50)), 1),
            "p99_us": round(float(np.percentile(t, 99)), 1),
            "run_p50_us": [round(float(np.percentile(s, 50)), 1) for s in samples[name]],
            "cpu_us": round(cpu[name] / (runs * calls), 1),
            "max_abs_diff": float(diff),
        }
    if ort_fn is not None:
        o, t = out["onnxruntime"], out["torch_inference_mode"]  # what rl.RLBackend runs
        out["onnx_over_torch"] = {k: round(o[k] / t[k], 3) for k in ("p50_us", "cpu_us")}
    return out


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--calls", type=int, default=2000, help="calls per runtime and round")
    p.add_argument("--block", type=int, default=100, help="calls before the next runtime")


def bench(a: argparse.Namespace) -> dict[str, Any]:
    return run_bench(a.checkpoint, a.runs, a.calls, a.block)
