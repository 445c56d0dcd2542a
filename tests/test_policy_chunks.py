"""The chunk executor: step alignment to the observation stamp, clamping, ensembling."""

from __future__ import annotations

import numpy as np
import pytest

from services.policy.chunks import Chunk, ChunkExecutor, ensemble_weights

MS = 1_000_000
DT = 33_333_333  # 30 Hz, as model_spec rounds it


def ramp(t0_ns: int, horizon: int = 8, offset: float = 0.0) -> Chunk:
    """A chunk whose step k holds the value offset + k in each of 2 dims."""
    steps = offset + np.arange(horizon, dtype=np.float32)
    return Chunk(t0_ns, DT, np.stack([steps, -steps], axis=1))


def test_a_chunk_executed_k_ticks_later_picks_the_step_in_effect() -> None:
    t0 = 1_000 * MS
    ex = ChunkExecutor("newest")
    ex.add(ramp(t0))
    picked = [float(ex.action(t0 + k * 20 * MS)[0]) for k in range(11)]  # type: ignore[index]
    # floor(k * 20 ms / 33.3 ms): 0 0 1 1 2 3 3 4 4 5 6
    assert picked == [0, 0, 1, 1, 2, 3, 3, 4, 4, 5, 6]
    for k in range(11):
        assert ramp(t0).step_at(t0 + k * 20 * MS) == (k * 20 * MS) // DT


def test_the_step_is_clamped_to_the_chunk() -> None:
    c = ramp(0, horizon=4)
    assert c.step_at(-5 * MS) == 0
    assert c.step_at(10_000 * MS) == 3
    ex = ChunkExecutor("newest")
    assert ex.action(0) is None
    ex.add(c)
    assert ex.action(10_000 * MS)[0] == 3  # type: ignore[index]


def test_newest_mode_uses_only_the_newest_chunk_and_ignores_older_arrivals() -> None:
    ex = ChunkExecutor("newest")
    ex.add(ramp(0, offset=0))
    ex.add(ramp(40 * MS, offset=100))
    assert len(ex) == 1
    assert ex.action(60 * MS)[0] == 100  # type: ignore[index]  # 20 ms after the newest: step 0
    ex.add(ramp(20 * MS, offset=500))  # computed before the newest: out of order
    assert ex.newest is not None and ex.newest.t0_ns == 40 * MS


def test_ensemble_weights_favour_the_oldest_chunk_as_in_act() -> None:
    w = ensemble_weights(3, 0.01)
    assert w.sum() == pytest.approx(1.0)
    assert np.allclose(w, np.exp(-0.01 * np.arange(3)) / np.exp(-0.01 * np.arange(3)).sum())
    assert w[0] > w[1] > w[2]
    assert np.allclose(ensemble_weights(4, 0.0), 0.25)


def test_ensembling_averages_the_chunks_that_cover_the_tick() -> None:
    ex = ChunkExecutor("ensemble", ensemble_m=0.5)
    ex.add(ramp(0, horizon=4, offset=0))  # covers [0, 133 ms)
    ex.add(ramp(100 * MS, horizon=4, offset=10))
    t = 120 * MS
    w = ensemble_weights(2, 0.5)
    # old chunk: step floor(120 / 33.3) = 3 -> 3; new one: step 0 -> 10
    assert ex.action(t)[0] == pytest.approx(w[0] * 3 + w[1] * 10)  # type: ignore[index]
    # at 140 ms the old chunk's span has ended: only the newest counts (its step 1)
    assert ex.action(140 * MS)[0] == pytest.approx(11)  # type: ignore[index]
    assert len(ex) == 1


def test_the_newest_chunk_always_counts_even_past_its_end() -> None:
    ex = ChunkExecutor("ensemble")
    ex.add(ramp(0, horizon=2))
    assert ex.action(1_000 * MS)[0] == 1  # type: ignore[index]


def test_unknown_execution_is_refused() -> None:
    with pytest.raises(ValueError, match="newest"):
        ChunkExecutor("average")  # type: ignore[arg-type]
