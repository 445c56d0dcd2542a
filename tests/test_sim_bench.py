"""The sim benchmark returns every number it promises (a very short run)."""

from __future__ import annotations

from services.sim.bench import run_bench


def test_run_bench_keys() -> None:
    out = run_bench(seconds_budget=1.5)
    assert set(out) == {
        "physics_rtf", "physics_tactile_rtf", "camera_fps", "tactile_dims",
        "hand_force_dims", "step_us_p50", "step_us_p99",
    }  # fmt: skip
    assert set(out["camera_fps"]) == {"head_left", "head_right", "wrist_left", "wrist_right"}
    assert out["tactile_dims"] == [1062, 1062] and out["hand_force_dims"] == [6, 6]
    assert out["physics_rtf"] > 0 and out["step_us_p99"] >= out["step_us_p50"] > 0
