"""`htd bench train`: training throughput and inference latency of HTD and ACT.

On a small synthetic dataset written here (4 episodes of 3 s at the sim's rates, 60x80
cameras), each model runs the real training loop (`training.train.train`: MCAP cache,
DataLoader with 1 worker, AdamW, EMA) at its default configuration, batch 8, for 10 steps
on `HTD_BENCH_THREADS` (1) threads; the first logged window (2 steps: start-up) is dropped.
Then `bench_inference` times the deployment path (`training.models.Actor`, what the policy
service runs) at batch 1, all cameras at the default resolution, dream heads off, on
`HTD_BENCH_INFER_THREADS` (1, the policy service's default) threads.

`htd bench train --json` prints ONE JSON object whose "models" list has one entry per
model: {"model", "params_m", "samples_per_s", "data_wait_frac", "infer_ms_p50",
"infer_ms_p99"}; the object also records the threads, batch, timed steps and wall time.
"""

from __future__ import annotations

import argparse
import json as json_mod
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from common.config import from_dict

MODELS = ("htd", "act")
BATCH = 8
STEPS = 10
WINDOW = 2  # steps per logged window
THREADS = int(os.environ.get("HTD_BENCH_THREADS", "1"))  # training (2 collapses under co-tenants)
INFER_THREADS = int(os.environ.get("HTD_BENCH_INFER_THREADS", "1"))  # as the policy service
INFER_ITERS = 200


def bench_training(preset_name: str, data: Path, out: Path) -> dict[str, float]:
    """samples/s and the fraction of step time spent waiting for data, after start-up."""
    from training.config import TrainConfig
    from training.train import train

    cfg = from_dict(
        TrainConfig,
        dict(
            preset=preset_name,
            data=str(data),
            out=str(out),
            steps=STEPS,
            batch_size=BATCH,
            warmup_steps=1,
            log_every=WINDOW,
            val_fraction=0.0,
            ckpt_every=STEPS,
            num_workers=1,
            cpu_threads=THREADS,
            progress=False,
            tensorboard="off",
        ),
    )
    train(cfg)
    rows = [json_mod.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    timed = [r for r in rows if "samples_per_s" in r][1:]
    step_s = [WINDOW * BATCH / r["samples_per_s"] for r in timed]  # seconds per window
    wait_s = [r["data_wait_frac"] * s for r, s in zip(timed, step_s, strict=True)]
    return {
        "samples_per_s": len(timed) * WINDOW * BATCH / sum(step_s),
        "data_wait_frac": sum(wait_s) / sum(step_s),
    }


def run() -> dict[str, Any]:
    from training.models.bench import bench_inference
    from training.synthetic_episodes import write_synthetic_dataset

    t0 = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory(prefix="htd-bench-train-") as tmp:
        data = Path(tmp) / "episodes"
        write_synthetic_dataset(data, episodes=4, seconds=3.0, camera_hw=(60, 80))
        for name in MODELS:
            row: dict[str, Any] = {"model": name}
            row.update(bench_training(name, data, Path(tmp) / f"run-{name}"))
            inf = bench_inference(name, iters=INFER_ITERS, threads=INFER_THREADS)
            row["params_m"] = round(inf.pop("params_m"), 3)
            row.update(inf)
            row = {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}
            results.append(row)
    return {
        "bench": "train",
        "device": "cpu",
        "threads": THREADS,
        "infer_threads": INFER_THREADS,
        "infer_iters": INFER_ITERS,
        "batch_size": BATCH,
        "timed_steps": STEPS - WINDOW,
        "models": results,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def add_args(p: argparse.ArgumentParser) -> None:
    """No options (threads: HTD_BENCH_THREADS, HTD_BENCH_INFER_THREADS)."""


def bench(args: argparse.Namespace) -> dict[str, Any]:
    """`run()` with the training loop's logging quieted and torch's thread count restored."""
    logging.getLogger("htd.train").setLevel(logging.WARNING)
    logging.getLogger("training.episodes").setLevel(logging.WARNING)
    prev = torch.get_num_threads()
    try:
        return run()
    finally:
        torch.set_num_threads(prev)
