"""The hot-swap benchmark end to end (policy service process, synthetic sim, zenoh)."""

from __future__ import annotations

import pytest

from services.policy.bench import missed, run_bench


def test_missed_ticks_count_the_30_hz_slots_without_a_chunk() -> None:
    ms = 1_000_000
    on_time = [k * 33_333_333 for k in range(31)]  # 1 s of chunks
    assert missed(on_time) == (0, 1.0)
    assert missed(on_time[:10] + on_time[12:])[0] == 2
    assert missed([0, 20 * ms, 60 * ms, 80 * ms])[0] == 0  # the 20/40 ms pattern of 50 Hz ticks


@pytest.mark.slow
def test_hot_swaps_refuse_every_bad_checkpoint() -> None:
    r = run_bench("htd", tiny=True, swaps=4, settle_s=0.3, baseline_s=1.0)
    assert r["swaps"] == 4 and r["bad_refused"] == 1 and r["valid_swapped"] == 3
    assert r["chunks"] > 0 and r["swap_latency_ms_max"] < 30_000
