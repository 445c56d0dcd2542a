"""The chunk executor: which action a 50 Hz command tick sends, from the model's chunks.

A chunk computed from the observation at time t0 holds H actions, `dt` apart (dt = 1/30 s,
the policy rate). Step k is the command for the interval [t0 + k dt, t0 + (k+1) dt): at a
tick at time t the executor reads step

    k = floor((t - t0) / dt), clamped to [0, H - 1]

which is ACT's / LeRobot's execution (step 0 is sent right after the observation; our
step k is the command the dataset recorded at frame t+k+1, see docs/training.md). Times
are integers in [ns] in one time base (the service uses sim time in lockstep, wall time in
realtime).

Two modes, chosen explicitly (`execution` in the policy config):
- "newest": the step of the newest chunk.
- "ensemble": ACT's temporal ensembling. Every chunk that still covers t (0 <= k < H; the
  newest always counts, clamped) gives its step for t; they are averaged with weights
  w_i = exp(-m i), i = 0 for the oldest chunk (ACT: older predictions weigh more, m = 0.01).
"""

from __future__ import annotations

from collections import deque
from typing import Literal, NamedTuple

import numpy as np

Execution = Literal["newest", "ensemble"]


class Chunk(NamedTuple):
    t0_ns: int  # observation time the chunk was computed from [ns]
    dt_ns: int  # time between steps [ns]
    actions: np.ndarray  # (H, D), physical units

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    def steps_since(self, t_ns: int) -> int:
        """floor((t - t0) / dt), unclamped (negative before t0, >= H past the end)."""
        return (t_ns - self.t0_ns) // self.dt_ns

    def step_at(self, t_ns: int) -> int:
        """The step in effect at t, clamped to the chunk."""
        return min(max(self.steps_since(t_ns), 0), self.horizon - 1)


def ensemble_weights(n: int, m: float) -> np.ndarray:
    """Normalized weights of n overlapping chunks, oldest first: exp(-m i) / sum."""
    w = np.exp(-m * np.arange(n, dtype=np.float64))
    return w / w.sum()


class ChunkExecutor:
    """Holds the chunks that still cover the present and picks the action for a tick."""

    def __init__(self, execution: Execution = "newest", ensemble_m: float = 0.01) -> None:
        if execution not in ("newest", "ensemble"):
            raise ValueError(f"execution={execution!r}; valid: 'newest', 'ensemble'")
        self.execution = execution
        self.ensemble_m = ensemble_m
        self.chunks: deque[Chunk] = deque()

    def __len__(self) -> int:
        return len(self.chunks)

    @property
    def newest(self) -> Chunk | None:
        return self.chunks[-1] if self.chunks else None

    def clear(self) -> None:
        self.chunks.clear()

    def add(self, chunk: Chunk) -> None:
        """Add a chunk; one older than the newest (out of order) is ignored."""
        if self.chunks and chunk.t0_ns < self.chunks[-1].t0_ns:
            return
        self.chunks.append(chunk)
        if self.execution == "newest":
            while len(self.chunks) > 1:
                self.chunks.popleft()

    def action(self, t_ns: int) -> np.ndarray | None:
        """The (D,) action for a tick at t_ns, or None without any chunk."""
        if not self.chunks:
            return None
        newest = self.chunks[-1]
        if self.execution == "newest":
            return newest.actions[newest.step_at(t_ns)]
        while len(self.chunks) > 1 and self.chunks[0].steps_since(t_ns) >= self.chunks[0].horizon:
            self.chunks.popleft()  # its span has ended
        steps = np.stack([c.actions[c.step_at(t_ns)] for c in self.chunks]).astype(np.float64)
        w = ensemble_weights(len(steps), self.ensemble_m)
        return (w[:, None] * steps).sum(axis=0)
