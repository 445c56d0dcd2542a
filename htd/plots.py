"""PNG figures of `htd results`: training curves and validation success per checkpoint.

matplotlib with the Agg backend (no display); imported only when a figure is drawn.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def metrics(run: Path) -> dict[str, dict[int, float]]:
    """{name: {step: value}} from run/metrics.jsonl; a resumed run's later row of a step
    wins. Rows that are not JSON objects (a line cut by a kill) are skipped."""
    series: dict[str, dict[int, float]] = {}
    path = run / "metrics.jsonl"
    if not path.exists():
        return series
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
            step = int(row["step"])
        except (ValueError, KeyError, TypeError):
            continue
        for k, v in row.items():
            if k != "step" and isinstance(v, int | float):
                series.setdefault(k, {})[step] = float(v)
    return series


def validation(select_file: Path) -> dict[int, float]:
    """{step: validation success rate} from OUT/select/P.json (empty if absent)."""
    if not select_file.exists():
        return {}
    data = json.loads(select_file.read_text())
    return {int(k): float(v["success_rate"]) for k, v in data.get("checkpoints", {}).items()}


def curves_png(out: Path, presets: list[str], dest: Path) -> Path | None:
    """One panel per preset: training and validation loss against the step (log scale)
    and, on the right axis, the validation success of each compared checkpoint. None if
    no preset has metrics yet."""
    runs = {p: metrics(out / "runs" / p) for p in presets}
    runs = {p: s for p, s in runs.items() if s.get("loss")}
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(runs)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (p, s) in zip(axes.flat, runs.items(), strict=False):
        _panel(ax, p, s, validation(out / "select" / f"{p}.json"))
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    plt.close(fig)
    return dest


def _panel(ax: Any, preset: str, s: dict[str, dict[int, float]], val: dict[int, float]) -> None:
    for key, style in (("loss", "-"), ("val_loss", "o-")):
        if s.get(key):
            steps = sorted(s[key])
            ax.plot(steps, [s[key][k] for k in steps], style, label=key, markersize=3)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title(preset)
    if val:
        right = ax.twinx()
        steps = sorted(val)
        right.plot(steps, [val[k] for k in steps], "s--", color="tab:green",
                   label="val success")  # fmt: skip
        right.set_ylim(-0.05, 1.05)
        right.set_ylabel("validation success")
    ax.legend(loc="upper right", fontsize=7)


def dream_png(found: dict[str, dict[str, Any]], dest: Path) -> Path | None:
    """Per horizon step: the future-force MAE of each dreaming preset (left) and the latent
    cosine / taxel MAE (right), from `htd train analyze` results. None if there are none."""
    if not found:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.2))
    for p, r in found.items():
        if "force_mae" in r:
            left.plot(range(1, len(r["force_mae"]) + 1), r["force_mae"], label=p)
        for k in ("latent_cosine", "tactile_mae"):
            if k in r:
                right.plot(range(1, len(r[k]) + 1), r[k], label=f"{p}: {k}")
    left.set(xlabel="horizon step", ylabel="future force MAE (normalized)")
    right.set(xlabel="horizon step", ylabel="latent cosine / taxel MAE")
    for ax in (left, right):
        ax.legend(fontsize=7)
    fig.tight_layout()
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    plt.close(fig)
    return dest
