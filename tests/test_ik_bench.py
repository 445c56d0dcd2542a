"""The IK benchmark runs and reports its keys (small sizes; the real numbers: docs)."""

from __future__ import annotations

from services.ik.bench import run_bench


def test_bench_runs() -> None:
    out = run_bench(n=20, n_full=5)
    assert set(out) >= {
        "reach_rate",
        "pos_err_mm_p50",
        "rot_err_deg_p50",
        "solve_ms_p50",
        "solve_ms_p99",
    }
    assert out["reach_rate"] >= 0.8
