"""The LBC bench's stable-range sweep (`--ranges`): the bound logic and one short real run."""

from __future__ import annotations

import numpy as np
import pytest

from common.commands import HIGH, LOW, NEUTRAL
from services.lbc.ranges import (
    SWEEP_DIMS,
    SWEEP_LIMITS,
    Hold,
    hold_values,
    judge_hold,
    stable_bound,
    sweep_ranges,
)


def holds(*spec: tuple[float, bool]) -> list[Hold]:
    return [Hold(v, ok, 0.0 if ok else 1.0, "" if ok else "error") for v, ok in spec]


def test_bound_is_the_last_pass_before_the_first_failure() -> None:
    assert stable_bound(holds((0.0, True), (0.1, True), (0.2, False))) == 0.1
    assert stable_bound(holds((0.0, True), (-0.1, True), (-0.2, True))) == -0.2  # limit passed
    assert stable_bound(holds((0.0, True), (0.1, False), (0.2, True))) == 0.0  # no second life
    assert stable_bound(holds((0.72, False))) is None  # even the nominal failed
    assert stable_bound([]) is None


@pytest.mark.parametrize(
    ("nominal", "limit", "step"),
    [(0.0, 1.0, 0.05), (0.0, -1.2, 0.05), (0.72, 0.2, 0.025), (0.72, 0.9, 0.025), (0.0, 1.8, 0.7)],
)
def test_hold_values_step_outwards_to_the_limit(nominal: float, limit: float, step: float) -> None:
    v = np.array(hold_values(nominal, limit, step))
    assert v[0] == nominal and v[-1] == pytest.approx(limit, abs=1e-12)
    d = np.diff(v) * np.sign(limit - nominal)
    assert np.all(d > 0) and np.all(d <= step + 1e-12)
    assert np.allclose(d[:-1], step)  # only the last step may be shorter


def test_hold_values_edge_cases() -> None:
    assert hold_values(0.5, 0.5, 0.1) == [0.5]
    with pytest.raises(ValueError, match="step"):
        hold_values(0.0, 1.0, 0.0)


def test_judge_hold() -> None:
    assert judge_hold(0.3, [0.05, 0.15], "", 0.1) == Hold(0.3, True, 0.1, "")  # mean == tol
    h = judge_hold(0.3, [0.05, 0.25], "", 0.1)
    assert not h.ok and h.why == "error" and h.error == pytest.approx(0.15)
    assert judge_hold(0.3, [0.0], "fall", 0.1, 0.29) == Hold(0.3, False, None, "fall", None)
    assert judge_hold(0.3, [0.01], "", 0.1, 0.29).reached == 0.29
    assert judge_hold(0.3, [], "unhealthy", 0.1).why == "unhealthy"


def test_sweep_limits_cover_the_command_ranges() -> None:
    for dim, (field, _) in SWEEP_DIMS.items():
        lo, hi = SWEEP_LIMITS[dim]
        assert lo < getattr(LOW, field) <= getattr(NEUTRAL, field) <= getattr(HIGH, field) < hi


def test_sweep_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="valid: h, roll, pitch, yaw"):
        sweep_ranges(dims=("z",))
    with pytest.raises(ValueError, match="window_s"):
        sweep_ranges(dims=("h",), hold_s=1.0, window_s=2.0)


def test_short_pitch_sweep_on_the_model_backend() -> None:
    """Coarse steps and short holds: forward up to 1.8 (beyond what the XYZ pitch can measure,
    so that side must stop), backward only to -0.4 (within what the controller tracks)."""
    out = sweep_ranges("model", workers=1, dims=("pitch",), step_angle=0.7, hold_s=1.2,
                       window_s=0.4, limits={"pitch": (-0.4, 1.8)})  # fmt: skip
    lo, hi = out["ranges"]["pitch"]
    assert -0.4 <= lo < NEUTRAL.pitch < hi < 1.8
    d_lo, d_hi = out["ranges_detail"]["pitch_lo"], out["ranges_detail"]["pitch_hi"]
    assert (d_lo["bound"], d_lo["stop"], d_lo["why"], d_lo["holds"]) == (-0.4, None, "limit", 2)
    assert d_lo["error"] < 0.1 and abs(d_lo["reached"] - -0.4) < 0.1  # measured, not commanded
    assert set(d_hi) == {"bound", "reached", "stop", "why", "error", "holds"}
    assert d_hi["why"] in ("fall", "error")
    tried = hold_values(0.0, 1.8, 0.7)  # 0, 0.7, 1.4, 1.8
    assert d_hi["stop"] == pytest.approx(tried[int(np.argmin(np.abs(np.array(tried) - hi))) + 1])
    assert out["ranges_protocol"]["limits"] == {"pitch": [-0.4, 1.8]}
