"""`htd train ...`: train a preset, make a synthetic dataset, or export to LeRobot.

    htd train --preset htd --data DIR --out RUN --steps N [--config run.toml] [--set k=v ...]
    htd train --out RUN --data DIR --resume latest        # continue a run
    htd train synth --out DIR [--episodes 8 --seconds 10]  # episodes at the sim's rates
    htd train export-lerobot --data DIR --out DIR [--preset htd --set model.image_hw=[64,80]]

Multi-GPU: `torchrun --nproc_per_node N -m training.cli --preset htd ...` (same flags).
Precedence: TOML file < flags < --set. `htd.cli` calls `train_main(argv)`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from typing import Any

from common.config import ConfigError, from_dict, load_toml, merge, parse_overrides

EXIT_CONFIG = 2


def _train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="htd train", description="train a policy preset")
    p.add_argument(
        "--preset", help="act, act_touch, htd_no_touch_td, htd_no_td, htd_dream_raw, htd"
    )
    p.add_argument("--data", help="folder of episode .mcap files (searched recursively)")
    p.add_argument("--out", help="run folder for checkpoints and metrics")
    p.add_argument("--steps", type=int, help="optimizer steps in total")
    p.add_argument("--batch-size", type=int, dest="batch_size")
    p.add_argument("--resume", help="'latest' or a step_* checkpoint folder")
    p.add_argument("--config", help="TOML file with TrainConfig keys ([model] for the model)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override, e.g. --set lr=3e-4 --set model.horizon=30")  # fmt: skip
    return p


def parse_train_config(argv: Sequence[str]) -> Any:
    from training.config import TrainConfig

    args = _train_parser().parse_args(argv)
    data: dict[str, Any] = load_toml(args.config) if args.config else {}
    flags = ("preset", "data", "out", "steps", "batch_size", "resume")
    data = merge(data, {k: getattr(args, k) for k in flags if getattr(args, k) is not None})
    data = merge(data, parse_overrides(args.set))
    cfg = from_dict(TrainConfig, data)
    if not cfg.data or not cfg.out:
        raise ConfigError("data and out are required (--data DIR --out RUN)")
    return cfg


def _synth(argv: Sequence[str]) -> int:
    from training.synthetic import write_synthetic_dataset

    p = argparse.ArgumentParser(prog="htd train synth", description="write synthetic episodes")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--camera-hw", type=int, nargs=2, default=(60, 80), metavar=("H", "W"))
    a = p.parse_args(argv)
    files = write_synthetic_dataset(a.out, a.episodes, a.seconds, camera_hw=tuple(a.camera_hw))
    print(f"wrote {len(files)} episodes to {a.out}")
    return 0


def _export(argv: Sequence[str]) -> int:
    from training.lerobot_export import export_main

    return export_main(argv)


def train_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `htd train ...`; returns the exit code (2 for a config error)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        if argv and argv[0] == "synth":
            return _synth(argv[1:])
        if argv and argv[0] == "export-lerobot":
            return _export(argv[1:])
        cfg = parse_train_config(argv)
        from training.train import train

        train(cfg)
        return 0
    except ConfigError as e:
        print(f"htd train: config error: {e}", file=sys.stderr)
        return EXIT_CONFIG


if __name__ == "__main__":
    sys.exit(train_main())
