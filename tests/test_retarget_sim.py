"""Retargeted hand targets driven through the sim's Physics."""

from __future__ import annotations

import mujoco
import numpy as np

from common import robot
from services.retarget.bench import run_bench
from services.retarget.dexpilot import HandRetargeter
from services.retarget.keypoints import named_poses, pinch_keypoints


def test_pinch_closes_in_physics() -> None:
    from common.g1.model import G1ModelConfig
    from services.sim.physics import Physics, PhysicsConfig

    sim = Physics(PhysicsConfig(model=G1ModelConfig(fixed_base=True, tactile=False), task=None))
    targets = {}
    for side in robot.SIDES:
        rt = HandRetargeter(side)
        rt.retarget(named_poses(side)["open"])
        for _ in range(5):
            targets[side] = rt.retarget(pinch_keypoints(side))
    sim.set_targets(hand_left=targets["left"], hand_right=targets["right"])
    for _ in range(300):  # 1.5 s for the hand PD to settle
        assert sim.step()
    m, d = sim.model, sim.data
    fromto = np.zeros(6)
    for side in robot.SIDES:
        thumb, index = m.geom(f"{side}_hand_thumb_4_col").id, m.geom(f"{side}_hand_index_2_col").id
        gap = mujoco.mj_geomDistance(m, d, thumb, index, 0.5, fromto)
        assert gap < 0.01, f"{side} thumb-index gap {gap * 1e3:.1f} mm"


def test_bench_runs() -> None:
    out = run_bench(frames=5, hold=25)
    assert out["pinch_gap_mm"] <= 10 and out["solves"] == 2 * 8 * 30
