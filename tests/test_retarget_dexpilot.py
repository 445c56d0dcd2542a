"""DexPilot on the generated hand: the numpy objective, URDF/MJCF agreement, pinch, mirror."""

from __future__ import annotations

import numpy as np
import pytest
from dex_retargeting.optimizer import DexPilotOptimizer

from common import robot
from services.retarget.bench import HandFK
from services.retarget.dexpilot import DexPilotParams, HandRetargeter
from services.retarget.keypoints import TIP_INDEX, named_poses, pinch_keypoints


@pytest.fixture(scope="module", params=robot.SIDES)
def rt(request: pytest.FixtureRequest) -> HandRetargeter:
    return HandRetargeter(request.param)


def test_params_checked() -> None:
    with pytest.raises(ValueError, match="scaling"):
        DexPilotParams(scaling=0.0)
    with pytest.raises(ValueError, match="project_dist"):
        DexPilotParams(project_dist=0.06, escape_dist=0.05)


@pytest.mark.parametrize("pose", ["open", "pinch", "fist"])
def test_numpy_objective_matches_library(rt: HandRetargeter, pose: str) -> None:
    kp = named_poses(rt.side)[pose]
    vec = rt.vectors(kp)
    rng = np.random.default_rng(1)
    for _ in range(3):
        last = rng.uniform(rt.limits[:, 0], rt.limits[:, 1])
        x = rng.uniform(rt.limits[:, 0], rt.limits[:, 1])
        rt.opt.projected[:] = False
        ours = rt.opt.get_objective_function(vec, np.zeros(0), last)
        rt.opt.projected[:] = False
        ref = DexPilotOptimizer.get_objective_function(
            rt.opt, vec, np.zeros(0), last.astype(np.float32)
        )
        g_ours, g_ref = np.zeros(6), np.zeros(6)
        v_ours, v_ref = ours(x, g_ours), ref(x, g_ref)
        reg = rt.opt.norm_delta * np.sum((x - last) ** 2)
        assert v_ours == pytest.approx(v_ref + reg, rel=1e-4, abs=1e-7)
        np.testing.assert_allclose(g_ours, g_ref, rtol=1e-3, atol=1e-6)


def test_urdf_matches_sim_hand(rt: HandRetargeter) -> None:
    """Joint names, limits and fingertips of the URDF (pinocchio, with the retargeter's
    coupling adaptor) against the sim's MJCF hand, for random actuator values."""
    fk = HandFK(rt.side)
    m, w = fk.model, rt.wrapper
    assert set(w.dof_joint_names) == {m.joint(i).name for i in range(m.njnt)}
    for i, name in enumerate(w.dof_joint_names):
        np.testing.assert_allclose(w.joint_limits[i], m.jnt_range[m.joint(name).id], atol=1e-7)
    rng = np.random.default_rng(5)
    tips = [
        w.get_link_index(f"{rt.side}_hand_{f}_tip")
        for f in ("thumb", "index", "middle", "ring", "little")
    ]
    for _ in range(5):
        q6 = rng.uniform(rt.limits[:, 0], rt.limits[:, 1])
        qpin = np.zeros(w.dof)
        qpin[rt.opt.idx_pin2target] = q6
        qpin = rt.opt.adaptor.forward_qpos(qpin)
        w.compute_forward_kinematics(qpin)
        pin_tips = np.array([w.get_link_pose(t)[:3, 3] for t in tips])
        fk.set(rt.joint_values(q6))
        np.testing.assert_allclose(pin_tips, fk.tip_pos(), atol=1e-6)


def test_pinch_closes_the_thumb_index_gap(rt: HandRetargeter) -> None:
    rt.reset()
    fk = HandFK(rt.side)
    for kp in (named_poses(rt.side)["open"], *[pinch_keypoints(rt.side)] * 5):
        q = rt.retarget(kp)
    fk.set(rt.joint_values(q))
    assert fk.pinch_gap() < 0.01  # thumb and index distal pads less than 1 cm apart
    tips = fk.tip_pos()
    # tip points: this hand's thumb cannot bring its tip point closer than ~26 mm
    assert np.linalg.norm(tips[0] - tips[1]) < 0.03


def test_left_and_right_agree_on_mirrored_keypoints() -> None:
    left, right = HandRetargeter("left"), HandRetargeter("right")
    for name, kp in named_poses("left").items():
        mirrored = kp * [1.0, -1.0, 1.0]
        np.testing.assert_allclose(named_poses("right")[name], mirrored, atol=1e-12)
        np.testing.assert_allclose(left.retarget(kp), right.retarget(mirrored), atol=2e-3)


def test_retarget_stays_in_range_and_rejects_bad_shapes(rt: HandRetargeter) -> None:
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = rt.retarget(named_poses(rt.side)["open"] + rng.normal(0, 0.02, (21, 3)))
        assert np.all(q >= rt.limits[:, 0]) and np.all(q <= rt.limits[:, 1])
    with pytest.raises(ValueError):
        rt.retarget(np.zeros((20, 3)))
    with pytest.raises(ValueError):
        rt.retarget(np.full((21, 3), np.nan))


def test_keypoint_shapes() -> None:
    poses = named_poses("left")
    assert set(poses) >= {"open", "fist", "pinch", "index_alone", "thumb_alone"}
    assert all(kp.shape == (21, 3) for kp in poses.values())
    pinch = poses["pinch"]
    np.testing.assert_allclose(pinch[TIP_INDEX["thumb"]], pinch[TIP_INDEX["index"]])
