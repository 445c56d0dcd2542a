"""The scripted insert_t operator: its plan is well formed and within the arm's reach."""

from __future__ import annotations

import numpy as np
import pytest

from common import messages as m
from services.teleop.mapping import MappingConfig, calibrate, map_operator
from services.teleop.operators import PHASES, SYNTHETIC_HEAD, Context, InsertTPlan, ScriptedInsertT


def _ctx(t: float, block_xy=(0.36, 0.09), yaw: float = 0.3) -> Context:
    base = m.BaseState(pos=np.array([-0.09, 0.0, 0.756]), quat=np.array([1.0, 0, 0, 0]))
    block = [*block_xy, 0.735, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    slot = [0.38, -0.10, 0.735, 1, 0, 0, 0]
    task = m.TaskState(names=b"block,slot", poses=np.array([block, slot]))
    return Context({"state/base": base, "sim/task": task}, t)


def test_phases_monotone_and_fit_the_episode() -> None:
    plan = InsertTPlan()
    assert np.all(np.diff(plan.marks) > 0)
    assert plan.marks[-1] < 16.0  # the collect profile's episode_s
    op = ScriptedInsertT(MappingConfig(), plan)
    op.reset(0)
    seen = [op.phase_at(t) for t in np.arange(0, plan.marks[-1], 0.02)]
    order = [PHASES.index(p) for p in seen]
    assert order == sorted(order) and set(seen) == set(PHASES)


@pytest.mark.parametrize("xy,yaw", [((0.30, 0.03), -0.4), ((0.42, 0.15), 0.4), ((0.36, 0.09), 0.0)])
def test_targets_within_reach_and_above_the_table(xy: tuple[float, float], yaw: float) -> None:
    cfg = MappingConfig()
    op = ScriptedInsertT(cfg, InsertTPlan(noise=0.0))
    op.reset(0)
    cal = calibrate(SYNTHETIC_HEAD)
    for t in np.arange(0.0, op.plan.marks[-1], 0.02):
        sample = op.sample(_ctx(t, xy, yaw))
        assert sample is not None
        body, wrist, hand = map_operator(sample, cal, cfg)
        p = wrist.pos[op.side]
        # palm origin: in front of the body, not below the table top (pelvis frame)
        assert 0.15 < p[0] < 0.55 and np.linalg.norm(p) < 0.75
        assert p[2] + 0.756 > 0.72 + 0.01
        assert 0.35 <= body.height <= 0.8 and abs(body.rpy[2]) <= 1.57


def test_grasp_pose_puts_the_stem_at_the_grip_point() -> None:
    from scipy.spatial.transform import Rotation

    op = ScriptedInsertT(MappingConfig(), InsertTPlan(noise=0.0))
    op.reset(0)
    b_r = Rotation.from_euler("z", 0.5)
    p, r = op.grasp_pose(np.array([0.5, 0.1, 0.06]), b_r)
    stem = np.array([0.5, 0.1, 0.06]) + b_r.apply([*op.plan.stem_centre, 0.0])
    np.testing.assert_allclose(r.inv().apply(stem - p), op.plan.grip, atol=1e-9)
    assert r.apply([0, 0, 1])[2] < -0.9  # palm down
    assert r.apply([1, 0, 0])[0] > 0.5  # fingers forward
    # the fingers are turned by yaw_offset from the block's x, towards the midline
    fingers = r.apply([1, 0, 0])
    yaw = np.arctan2(fingers[1], fingers[0])
    np.testing.assert_allclose(yaw, 0.5 - op.plan.yaw_offset, atol=1e-9)


def test_grip_pose_curls_only_index_and_thumb() -> None:
    from services.retarget.keypoints import TIP_INDEX

    op = ScriptedInsertT(MappingConfig())
    for side in ("left", "right"):
        kp = op.kp[side]
        for f in ("ring", "little", "middle"):
            i = TIP_INDEX[f]
            np.testing.assert_allclose(kp["grip"][i], kp["open"][i], atol=1e-12)
        i = TIP_INDEX["index"]
        assert np.linalg.norm(kp["grip"][i] - kp["open"][i]) > 0.05


@pytest.mark.slow
def test_the_scripted_operator_inserts_the_block_on_seed_0_in_the_harness() -> None:
    """The whole teleop chain in the in-process lockstep harness (deterministic for a seed):
    seed 0 is one of the 19 of seeds 0-19 on which the operator inserts the T (README)."""
    from services.teleop.harness import Harness

    h = Harness()
    try:
        r = h.run_episode(0, verbose=False)
    finally:
        h.close()
    assert r.success and r.reason == "done", (r.score, r.best_score, r.reason)
    assert r.t_end < h.episode_s


def test_a_restarted_teleop_joins_the_episode_under_way() -> None:
    """#20: teleop started mid-episode (it missed the start event) takes the running
    episode from `episode/current`: the operator is reset to its seed and timed from the
    episode's start, as the one that was killed was; a later start event still wins."""
    from common.bus import BusConfig
    from common.membus import MemBus
    from common.service import Tick
    from services.teleop.service import TeleopConfig, TeleopService

    def started(seed: int, episode: int) -> m.EpisodeEvent:
        return m.EpisodeEvent(event=0, task=b"insert_t", seed=seed, episode=episode)

    bus = MemBus()
    svc = TeleopService(TeleopConfig(clock="lockstep", bus=BusConfig(rendezvous="")), bus)
    svc.setup()
    seeds: list[int] = []
    reset = svc.operator.reset
    svc.operator.reset = lambda seed: (seeds.append(seed), reset(seed))[1]  # type: ignore[method-assign]
    svc.run_tick(Tick(0, 2_000_000_000, 0, 400), None)
    assert (svc.episode, svc.t0_ns) == (-1, None)  # no episode known
    bus.publisher(m.EPISODE_CURRENT).put(started(7, 3), sim_ns=1_000_000_000)
    svc.run_tick(Tick(1, 2_000_000_000, 0, 400), None)
    assert (svc.episode, svc.t0_ns, seeds) == (3, 1_000_000_000, [7])
    bus.publisher(m.EPISODE).put(started(8, 4), sim_ns=3_000_000_000)
    bus.publisher(m.EPISODE_CURRENT).put(started(7, 3), sim_ns=1_000_000_000)  # a stale one
    svc.run_tick(Tick(2, 3_000_000_000, 0, 600), None)
    assert (svc.episode, svc.t0_ns, seeds) == (4, 3_000_000_000, [7, 8])
