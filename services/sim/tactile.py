"""Simulated tactile skin: the depths of the pads (`common.g1.tactile_pads`) as raw counts.

Depth to counts (a Winkler-foundation skin): each taxel is an independent linear spring of the
elastomer skin, pressure p = (E / h) * depth with E/h = `TactileConfig.skin_stiffness` [Pa/m];
raw counts = round(4095 * p / full_scale_pressure), saturating at 4095. With the defaults a
depth of 1 mm reads full scale and 0.1 mm reads ~410 counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import robot


@dataclass(frozen=True)
class TactileConfig:
    """Depth-to-count model of the simulated skin.

    skin_stiffness: E/h of the skin, [Pa/m]; full_scale_pressure: pressure at 4095, [Pa].
    """

    skin_stiffness: float = 1.0e9
    full_scale_pressure: float = 1.0e6

    def __post_init__(self) -> None:
        if self.skin_stiffness <= 0 or self.full_scale_pressure <= 0:
            raise ValueError("TactileConfig: skin_stiffness and full_scale_pressure must be > 0")

    @property
    def counts_per_metre(self) -> float:
        return robot.TACTILE_MAX * self.skin_stiffness / self.full_scale_pressure


def counts(sensordata: np.ndarray, addresses: np.ndarray, cfg: TactileConfig) -> np.ndarray:
    """Raw counts 0..4095 (uint16) of one hand from the depths at `addresses`."""
    depth = np.maximum(sensordata[addresses], 0.0)
    return np.minimum(np.rint(depth * cfg.counts_per_metre), robot.TACTILE_MAX).astype(np.uint16)
