"""The hot-swap benchmark end to end (policy service process, synthetic sim, zenoh)."""

from __future__ import annotations

from services.policy.bench import gap_report, gap_slots, missed, run_bench


def test_missed_ticks_count_the_30_hz_slots_without_a_chunk() -> None:
    ms = 1_000_000
    on_time = [k * 33_333_333 for k in range(31)]  # 1 s of chunks
    assert missed(on_time) == (0, 1.0)
    assert missed(on_time[:10] + on_time[12:])[0] == 2
    assert missed([0, 20 * ms, 60 * ms, 80 * ms])[0] == 0  # the 20/40 ms pattern of 50 Hz ticks


def test_gap_slots_are_not_hidden_by_an_extra_chunk() -> None:
    slot = 1e9 / 30
    ns = [int(i * slot) for i in range(10)] + [int(13 * slot), int(13.5 * slot), int(14 * slot)]
    assert missed(ns)[0] == 2  # 15 slots, 13 chunks: the extra one at 13.5 hides a miss
    assert gap_slots(ns) == 3  # slots 10, 11, 12
    r = gap_report(ns, [int(8.5 * slot)])
    assert r["gap_slots"] == 3 and r["gaps_ms_after_request"] == [round(0.5 * slot / 1e6, 1)]
    assert gap_report(ns, [])["gaps_ms_after_request"] == [None]


def test_hot_swaps_refuse_every_bad_checkpoint() -> None:
    """Kept in the default suite (~10 s): the only test of the policy service as a process
    on zenoh there (`htd eval`'s is slow). One pass over b, bad, a."""
    r = run_bench("htd", tiny=True, swaps=3, settle_s=0.3, baseline_s=0.5)
    assert r["swaps"] == 3 and r["bad_refused"] == 1 and r["valid_swapped"] == 2
    assert r["chunks"] > 0 and r["swap_latency_ms_max"] < 30_000
