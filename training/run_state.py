"""A training run's folder: step checkpoints, the `latest` link and the resume state.

    out/
      step_0005000/            one checkpoint, moved in with one os.replace:
        model.safetensors      \\ written by training.models.save_checkpoint; the policy
        config.json            /  loads this folder with load_checkpoint
        optimizer.safetensors  AdamW moments per parameter index + RNG states
        train_state.json       step, optimizer param groups
      latest -> step_0005000   a symlink, swapped atomically
      metrics.jsonl            one JSON object per log line

No pickle anywhere: tensors in safetensors, everything else in JSON.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from training.models import HTD, ModelConfig, save_checkpoint
from training.models.checkpoint import CONFIG_FILE, WEIGHTS_FILE

OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "train_state.json"
LATEST = "latest"


def step_dir(out: str | os.PathLike[str], step: int) -> Path:
    return Path(out) / f"step_{step:07d}"


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def save_run_checkpoint(
    out: str | os.PathLike[str],
    step: int,
    model: HTD,
    config: ModelConfig,
    optimizer: torch.optim.Optimizer,
    extra: dict[str, Any],
    keep_last: int = 0,
) -> Path:
    """Write out/step_N (policy checkpoint + resume state) atomically; point `latest` at it."""
    out = Path(out)
    target = step_dir(out, step)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=out)) / target.name
    try:
        save_checkpoint(staging, model, config, extra)
        tensors, groups = _optimizer_state(optimizer)
        tensors.update(_rng_state())
        save_file(tensors, staging / OPTIM_FILE)
        (staging / STATE_FILE).write_text(json.dumps({"step": step, "param_groups": groups}))
        for name in (OPTIM_FILE, STATE_FILE):
            _fsync(staging / name)
        for f in staging.iterdir():  # readable by the policy service's user too
            f.chmod(0o644)
        staging.chmod(0o755)
        if target.exists():
            shutil.rmtree(target)
        os.replace(staging, target)
    finally:
        shutil.rmtree(staging.parent, ignore_errors=True)
    link = out / f".{LATEST}.tmp"
    link.unlink(missing_ok=True)
    link.symlink_to(target.name)
    os.replace(link, out / LATEST)
    if keep_last:
        for old in sorted(out.glob("step_*"))[:-keep_last]:
            shutil.rmtree(old, ignore_errors=True)
    return target


def _optimizer_state(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[Any]]:
    sd = opt.state_dict()
    tensors = {
        f"optim.{i}.{name}": v.detach().cpu().contiguous()
        for i, state in sd["state"].items()
        for name, v in state.items()
        if isinstance(v, torch.Tensor)
    }
    return tensors, sd["param_groups"]


def _rng_state() -> dict[str, torch.Tensor]:
    rng = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            rng[f"rng.cuda.{i}"] = s
    return rng


def resolve_resume(out: str | os.PathLike[str], resume: str) -> Path:
    """`resume` = "latest" (out/latest) or a step folder; must hold the resume state."""
    path = Path(out) / LATEST if resume == "latest" else Path(resume)
    path = path.resolve()
    if not (path / STATE_FILE).exists():
        raise FileNotFoundError(f"{path}: no {STATE_FILE}; not a training checkpoint")
    return path


def load_run_checkpoint(
    path: str | os.PathLike[str], model: HTD, optimizer: torch.optim.Optimizer
) -> tuple[int, dict[str, Any]]:
    """Restore weights, optimizer and RNG states in place; return (step, extra)."""
    path = Path(path)
    meta = json.loads((path / CONFIG_FILE).read_text())
    saved = ModelConfig.from_dict(meta["model"])
    if saved != model.config:
        diff = {k: v for k, v in saved.to_dict().items() if model.config.to_dict()[k] != v}
        raise ValueError(f"{path}: model config differs from this run's: {diff}")
    model.load_state_dict(load_file(path / WEIGHTS_FILE), strict=True)
    state = json.loads((path / STATE_FILE).read_text())
    tensors = load_file(path / OPTIM_FILE)
    per_param: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith("optim."):
            _, i, name = key.split(".", 2)
            per_param.setdefault(int(i), {})[name] = v
    groups = state["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    optimizer.load_state_dict({"state": per_param, "param_groups": groups})
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)
    return int(state["step"]), meta["extra"]
