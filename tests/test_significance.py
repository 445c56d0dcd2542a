"""The significance figures of `htd results`: Fisher's exact test and the paired bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from htd import significance as sig
from htd.results import significance_lines


def episodes(successes: list[bool], scores: list[float], seed0: int = 1_000_000) -> list[dict]:
    return [{"seed": seed0 + i, "success": s, "score": c}
            for i, (s, c) in enumerate(zip(successes, scores, strict=True))]  # fmt: skip


def test_fisher_matches_the_hypergeometric_tail() -> None:
    # 12/20 against 4/20: P(X >= 12) with X ~ Hypergeom(40 total, 16 successes, 20 drawn)
    tail = sum(math.comb(16, k) * math.comb(24, 20 - k) for k in range(12, 17)) / math.comb(40, 20)
    greater, two = sig.fisher(12, 20, 4, 20)
    assert greater == pytest.approx(tail, rel=1e-9)
    assert greater < 0.05 and two >= greater
    assert sig.fisher(2, 20, 0, 20)[1] == pytest.approx(0.487, abs=1e-3)  # the figure


def test_equal_models_are_not_significant() -> None:
    greater, two = sig.fisher(7, 20, 7, 20)
    assert greater > 0.5 and two == pytest.approx(1.0)


def test_the_bootstrap_interval_covers_the_mean_and_is_repeatable() -> None:
    rng = np.random.default_rng(3)
    d = rng.normal(0.2, 0.3, size=20)
    lo, hi = sig.paired_bootstrap(d)
    assert lo < d.mean() < hi
    assert (lo, hi) == sig.paired_bootstrap(d)  # fixed seed: the same table on a rerun
    se = d.std(ddof=1) / np.sqrt(d.size)  # about mean +- 1.96 standard errors
    assert hi - lo == pytest.approx(2 * 1.96 * se, rel=0.25)
    assert sig.paired_bootstrap([0.5] * 10) == (0.5, 0.5)


def test_compare_pairs_by_seed_and_uses_only_the_shared_seeds() -> None:
    a = episodes([True] * 6 + [False] * 4, [1.0] * 6 + [0.4] * 4)
    b = episodes([False] * 10, [0.2] * 10)[::-1] + episodes([True], [1.0], seed0=2_000_000)
    c = sig.compare("htd", a, "act", b)
    assert (c.seeds, c.success_a, c.success_b) == (10, 6, 0)
    assert c.success_diff == pytest.approx(0.6)
    assert c.score_diff == pytest.approx(0.76 - 0.2)
    assert c.score_ci[0] <= c.score_diff <= c.score_ci[1]
    assert c.p_greater < 0.05
    with pytest.raises(ValueError, match="share no evaluated seed"):
        sig.compare("x", a, "y", episodes([True], [1.0], seed0=5))


def test_the_report_compares_htd_with_the_better_act() -> None:
    ev = {
        "act": episodes([False] * 10, [0.0] * 10),
        "act_touch": episodes([True] + [False] * 9, [0.5] + [0.1] * 9),
        "htd": episodes([True] * 7 + [False] * 3, [1.0] * 7 + [0.3] * 3),
        "htd_dream_raw": episodes([True] * 5 + [False] * 5, [1.0] * 5 + [0.2] * 5),
    }
    text = "\n".join(significance_lines(ev))
    assert "the better ACT model is `act_touch`" in text
    assert "| `htd` vs `act_touch` | 10 | 7/10 vs 1/10 | +0.60 |" in text
    assert "| `htd` vs `htd_dream_raw` | 10 | 7/10 vs 5/10 | +0.20 |" in text
    assert "htd_no_td" not in text  # not evaluated: no row
    assert significance_lines({"htd": ev["htd"]}) == []
