"""Training commands: uniform over the paper's ranges (common/commands.py: LOW, HIGH),
with the height curriculum and a share of standing commands.

The height's lower bound starts at `CurriculumConfig.height_start` (0.5 m) and steps down to
the range's 0.35 m whenever the robots track height well and survive (see `update`). By
default the other fields are uniform over their full ranges from the start (as in the
paper); `range_start` < 1 adds a range curriculum for short runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.commands import HIGH, LOW

LOW_A = np.array(LOW)
HIGH_A = np.array(HIGH)


@dataclass(frozen=True)
class CurriculumConfig:
    """height_start: the first lower bound of h [m]; height_step: how far it moves per level;
    advance when the mean height-tracking reward (0..1) over the last batch of episodes is
    above `advance_tracking` and the mean episode lasted `advance_survival` of its maximum.
    stand_prob: share of commands with zero velocity (the standing-contact reward needs
    them; uniform sampling alone almost never gives |v| + |wz| < 0.1).
    range_start: every non-height field's range is first scaled about zero by this and grows
    by `range_step` per level up to 1.0 (the paper's ranges); 1.0 = no range curriculum.
    """

    height_start: float = 0.5
    height_step: float = 0.05
    advance_tracking: float = 0.6
    advance_survival: float = 0.8
    stand_prob: float = 0.2
    range_start: float = 1.0
    range_step: float = 0.1

    def __post_init__(self) -> None:
        if not LOW.height <= self.height_start <= HIGH.height:
            raise ValueError(f"CurriculumConfig.height_start must be in [{LOW.height}, "
                             f"{HIGH.height}], got {self.height_start}")  # fmt: skip
        if not 0.0 <= self.stand_prob <= 1.0 or not 0.0 < self.range_start <= 1.0:
            raise ValueError("CurriculumConfig: stand_prob in [0, 1], range_start in (0, 1]")


class CommandCurriculum:
    """Samples (n, 7) commands in Command order and keeps the height curriculum's level."""

    def __init__(self, cfg: CurriculumConfig) -> None:
        self.cfg = cfg
        self.height_low = cfg.height_start
        self.scale = cfg.range_start

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (low, high), each (7,)."""
        lo, hi = self.scale * LOW_A, self.scale * HIGH_A
        lo[3], hi[3] = self.height_low, HIGH.height
        return lo, hi

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        lo, hi = self.bounds()
        cmd = rng.uniform(lo, hi, size=(n, 7))
        stand = rng.random(n) < self.cfg.stand_prob
        cmd[stand, :3] = 0.0
        return cmd

    def update(self, height_tracking: float, survival: float) -> bool:
        """One level further (height bound down, ranges wider) if the robots are ready;
        True if anything moved."""
        c = self.cfg
        ready = height_tracking > c.advance_tracking and survival > c.advance_survival
        if not ready or (self.height_low <= LOW.height + 1e-9 and self.scale >= 1.0):
            return False
        self.height_low = max(LOW.height, self.height_low - c.height_step)
        self.scale = min(1.0, self.scale + c.range_step)
        return True

    def state(self) -> dict[str, float]:
        return {"height_low": self.height_low, "range_scale": self.scale}

    def load_state(self, state: dict[str, float]) -> None:
        self.height_low = float(state["height_low"])
        self.scale = float(state.get("range_scale", 1.0))
