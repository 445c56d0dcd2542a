"""torchrun with 2 CPU processes (gloo): the ranks stay identical and rank 0 checkpoints."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

from tests.conftest import ROOT, free_port
from training.synthetic_episodes import tiny_model, write_synthetic_dataset


@pytest.mark.slow  # ~10 s: two torchrun processes each import torch and train
def test_two_process_ddp_ranks_agree(tmp_path: Path) -> None:
    data = tmp_path / "episodes"
    write_synthetic_dataset(data, episodes=3, seconds=2.0, camera_hw=(36, 48))
    out = tmp_path / "run"
    sets = [f"model.{k}={json.dumps(list(v) if isinstance(v, tuple) else v)}"
            for k, v in tiny_model().items()]  # fmt: skip
    cmd = [
        sys.executable, "-m", "torch.distributed.run",
        "--nproc_per_node", "2", "--master_port", str(free_port()),
        "-m", "htd.cli", "train",
        "--preset", "htd", "--data", str(data), "--out", str(out), "--steps", "4",
        "--batch-size", "4",
        *(a for s in [*sets, "ckpt_every=2", "val_every=2", "warmup_steps=1", "num_workers=0",
                      "progress=false", "tensorboard=off", "log_every=1"] for a in ("--set", s)),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    sums = [r["replica_checksums"] for r in rows if "replica_checksums" in r]
    assert len(sums) == 2  # steps 2 and 4, gathered from both ranks
    for s in sums:
        assert len(s) == 2 and s[0] == s[1]
    assert sums[0] != sums[1]  # the weights did move
    assert [r["step"] for r in rows if "loss" in r] == [1, 2, 3, 4]  # rank 0 logs only
    w = load_file(out / "latest" / "model.safetensors")
    assert not any(k.startswith("module.") for k in w)  # never the DDP wrapper's names
    saved = sum(float(v.double().abs().sum()) for v in w.values())
    assert saved == pytest.approx(sums[-1][0], rel=1e-12)  # rank 0 saved what both hold
    meta = json.loads((out / "latest" / "config.json").read_text())
    assert meta["extra"]["provenance"]["world_size"] == 2
