"""LBC command ranges, clamping with counters, the neutral command."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.commands import (
    FIELDS,
    HIGH,
    LOW,
    NEUTRAL,
    CommandCounters,
    clamp_command,
    from_body_command,
    sample_command,
)


def test_ranges_are_the_papers() -> None:
    assert LOW == (-0.5, -0.5, -1.57, 0.35, -0.7, -0.52, -1.57)
    assert HIGH == (0.5, 0.5, 1.57, 0.8, 0.7, 1.57, 1.57)
    assert tuple(NEUTRAL) == (0.0, 0.0, 0.0, 0.72, 0.0, 0.0, 0.0)
    assert FIELDS == ("vx", "vy", "wz", "height", "roll", "pitch", "yaw")


def test_in_range_passes_unchanged_and_uncounted() -> None:
    c = CommandCounters()
    v = np.array([0.1, -0.2, 0.3, 0.6, 0.1, 0.5, -0.4])
    assert np.array_equal(clamp_command(v, c).as_array(), v)
    assert (c.clamped, c.nonfinite) == (0, 0)


def test_out_of_range_is_clamped_and_counted() -> None:
    c = CommandCounters()
    out = clamp_command(np.array([2.0, 0, 0, 0.1, 0, 3.0, 0]), c)
    assert out.vx == 0.5 and out.height == 0.35 and out.pitch == 1.57
    assert c.clamped == 1 and c.nonfinite == 0
    assert c.per_field["vx"] == c.per_field["height"] == c.per_field["pitch"] == 1


def test_nan_becomes_neutral_and_is_counted() -> None:
    c = CommandCounters()
    out = clamp_command(np.array([np.nan, 0.2, np.inf, np.nan, 0.1, -np.inf, 0.0]), c)
    assert out == NEUTRAL._replace(vy=0.2, roll=0.1)
    assert c.nonfinite == 1 and c.per_field["height"] == 1


def test_wrong_size_raises() -> None:
    with pytest.raises(ValueError, match="7 values"):
        clamp_command(np.zeros(6))


def test_body_command_order() -> None:
    v = from_body_command(np.array([1.0, 2, 3]), np.array([4.0, 5, 6]), 7.0)
    assert list(v) == [1, 2, 3, 7, 4, 5, 6]


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=7, max_size=7))
def test_clamped_is_always_in_range(values: list[float]) -> None:
    out = clamp_command(np.array(values)).as_array()
    assert np.all(np.isfinite(out))
    assert np.all(out >= np.array(LOW)) and np.all(out <= np.array(HIGH))


def test_sample_is_in_range() -> None:
    rng = np.random.default_rng(0)
    for _ in range(100):
        c = sample_command(rng).as_array()
        assert np.all(c >= np.array(LOW)) and np.all(c <= np.array(HIGH))
