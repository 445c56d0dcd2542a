"""Significance of a difference between two evaluated models on the same seeds.

Two figures per pair (A against B), as `htd results` prints them:

- success: A's rate minus B's, with Fisher's exact test on the 2x2 table (successes and
  failures of each), one-sided for "A succeeds more often than B" (the paper's claim) and
  two-sided;
- task score: the mean of A's per-seed score minus B's, with a paired bootstrap 95 %
  interval: the seeds are resampled with replacement (both models' episodes of a seed
  stay together: every model runs the same seeds), 10,000 times, from a fixed seed, so the
  interval is the same on every rerun.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

BOOTSTRAP = 10_000
BOOTSTRAP_SEED = 0


class Comparison(NamedTuple):
    a: str
    b: str
    seeds: int  # the seeds both were evaluated on
    success_a: int
    success_b: int
    success_diff: float  # rate A - rate B
    p_greater: float  # Fisher exact, one-sided: A's success rate > B's
    p_two_sided: float
    score_diff: float  # mean over the seeds of score A - score B
    score_ci: tuple[float, float]  # paired bootstrap 95 % interval of score_diff


def fisher(success_a: int, n_a: int, success_b: int, n_b: int) -> tuple[float, float]:
    """(one-sided p for "A > B", two-sided p) of Fisher's exact test."""
    from scipy.stats import fisher_exact

    table = [[success_a, n_a - success_a], [success_b, n_b - success_b]]
    greater = float(fisher_exact(table, alternative="greater").pvalue)
    two = float(fisher_exact(table, alternative="two-sided").pvalue)
    return greater, two


def paired_bootstrap(
    diffs: Sequence[float] | np.ndarray,
    n: int = BOOTSTRAP,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile interval of the mean of `diffs` (one per seed) under resampling of seeds."""
    d = np.asarray(diffs, dtype=float)
    if d.size == 0:
        raise ValueError("paired_bootstrap: no seeds")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(n, d.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def compare(a: str, episodes_a: Sequence[Mapping[str, Any]], b: str,
            episodes_b: Sequence[Mapping[str, Any]]) -> Comparison:  # fmt: skip
    """A against B on the seeds both have (`htd eval`'s per-episode records: seed, success,
    score)."""
    by_a = {int(e["seed"]): e for e in episodes_a}
    by_b = {int(e["seed"]): e for e in episodes_b}
    seeds = sorted(by_a.keys() & by_b.keys())
    if not seeds:
        raise ValueError(f"compare: {a} and {b} share no evaluated seed")
    sa = sum(bool(by_a[s]["success"]) for s in seeds)
    sb = sum(bool(by_b[s]["success"]) for s in seeds)
    n = len(seeds)
    greater, two = fisher(sa, n, sb, n)
    diffs = [float(by_a[s]["score"]) - float(by_b[s]["score"]) for s in seeds]
    return Comparison(a, b, n, sa, sb, (sa - sb) / n, greater, two, float(np.mean(diffs)),
                      paired_bootstrap(diffs))  # fmt: skip


def better(presets: Sequence[str], episodes: Mapping[str, Sequence[Mapping[str, Any]]]) -> str:
    """The one of `presets` with the highest success rate (ties: the higher mean score)."""

    def key(p: str) -> tuple[float, float]:
        eps = episodes[p]
        return (float(np.mean([bool(e["success"]) for e in eps])),
                float(np.mean([float(e["score"]) for e in eps])))  # fmt: skip

    return max(presets, key=key)


def row(c: Comparison) -> str:
    """One markdown table row for `c`."""
    lo, hi = c.score_ci
    return (
        f"| `{c.a}` vs `{c.b}` | {c.seeds} | {c.success_a}/{c.seeds} vs {c.success_b}/{c.seeds} "
        f"| {c.success_diff:+.2f} | {c.p_greater:.3g} | {c.p_two_sided:.3g} "
        f"| {c.score_diff:+.3f} [{lo:+.3f}, {hi:+.3f}] |"
    )


HEADER = (
    "| comparison | seeds | successes | success difference | Fisher p (one-sided, A > B) "
    "| Fisher p (two-sided) | score difference [bootstrap 95 % interval] |\n"
    "|---|---|---|---|---|---|---|"
)
