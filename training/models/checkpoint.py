"""Checkpoints: one directory with model.safetensors and config.json, written atomically.

config.json holds {"format", "model": ModelConfig fields, "extra": caller's JSON data}
(normalization statistics, the observation/action spec, provenance). Nothing is pickled.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save_file

from .config import ModelConfig
from .htd import HTD

FORMAT = "htd-model/1"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def save_checkpoint(
    directory: str | os.PathLike[str],
    model: HTD,
    config: ModelConfig,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write the checkpoint into a temp dir beside `directory`, then os.replace it in.

    An existing checkpoint at `directory` is swapped out and removed afterwards.
    `extra` must be JSON-serializable.
    """
    if model.config != config:
        raise ValueError(
            "config differs from model.config; save the config the model was built with"
        )
    target = Path(directory)
    target.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({"format": FORMAT, "model": config.to_dict(), "extra": extra or {}}, indent=2)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        save_file(state, tmp / WEIGHTS_FILE, metadata={"format": FORMAT})
        (tmp / CONFIG_FILE).write_text(meta)
        for name in (WEIGHTS_FILE, CONFIG_FILE):
            with open(tmp / name, "rb") as f:
                os.fsync(f.fileno())
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
            os.replace(target, old / target.name)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def load_checkpoint(
    directory: str | os.PathLike[str], device: str = "cpu"
) -> tuple[HTD, ModelConfig, dict[str, Any]]:
    """Rebuild the model from config.json and load its weights strictly; returns it in eval mode."""
    d = Path(directory)
    meta = json.loads((d / CONFIG_FILE).read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{d}: checkpoint format {meta.get('format')!r}, expected {FORMAT!r}")
    config = ModelConfig.from_dict(meta["model"])
    model = HTD(config)
    model.load_state_dict(load_file(d / WEIGHTS_FILE, device=device), strict=True)
    return model.to(device).eval(), config, meta["extra"]
