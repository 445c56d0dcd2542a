"""Tactile pads: layout, flat order, and localisation of a press on named patches."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common import robot
from common.g1 import tactile_pads
from common.g1.hand import HandParams
from common.g1.index import make_index
from common.g1.model import G1ModelConfig, build_model
from services.sim import tactile

PRESSER_HALF = 0.0012  # [m] half side of the pressing box's face (< the finest pitch)


class _Presser:
    """A scene with one mocap box, used to press on a pad."""

    def add_to_spec(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(name="presser", mocap=True, pos=(2, 2, 2))
        size = (PRESSER_HALF, PRESSER_HALF, 0.004)
        body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=size, contype=1, conaffinity=3)


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model, _ = build_model(G1ModelConfig(fixed_base=True), _Presser())
    return model, mujoco.MjData(model)


def _press(model: mujoco.MjModel, data: mujoco.MjData, side: str, pad: tactile_pads.Pad,
           depth: float) -> np.ndarray:  # fmt: skip
    """Press `depth` [m] on the pad's middle taxel; return the hand's counts."""
    mujoco.mj_resetData(model, data)
    mujoco.mj_kinematics(model, data)
    b = model.body(pad.link).id
    rot = data.xmat[b].reshape(3, 3)
    middle = (pad.patch.rows // 2) * pad.patch.cols + pad.patch.cols // 2
    centre = data.xpos[b] + rot @ pad.taxels()[middle]
    normal = rot @ np.array(pad.normal)
    frame = np.stack([rot @ np.array(pad.row_dir), rot @ np.array(pad.col_dir), normal], 1)
    if np.linalg.det(frame) < 0:
        frame[:, 0] *= -1
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, frame.ravel())
    data.mocap_pos[0] = centre + normal * (0.004 - depth)
    data.mocap_quat[0] = quat
    mujoco.mj_forward(model, data)
    ix = make_index(model)
    hand = ix.hands[robot.SIDES.index(side)]
    return tactile.counts(data.sensordata, hand.tactile_adr, tactile.TactileConfig())


def test_layout_matches_robot_constants() -> None:
    for side in robot.SIDES:
        pads = tactile_pads.pad_layout(HandParams(), side)
        assert [p.patch for p in pads] == list(robot.TACTILE_PATCHES)
        assert sum(p.taxels().shape[0] for p in pads) == robot.N_TAXELS == 1062


def test_grids_are_row_major() -> None:
    pad = tactile_pads.pad_layout(HandParams(), "left")[1]  # pinky nail, 12 x 8
    pts = pad.taxels()
    step_col = pts[1] - pts[0]
    step_row = pts[pad.patch.cols] - pts[0]
    np.testing.assert_allclose(step_col / np.linalg.norm(step_col), pad.col_dir, atol=1e-12)
    np.testing.assert_allclose(step_row / np.linalg.norm(step_row), pad.row_dir, atol=1e-12)


def test_depth_to_counts_saturates() -> None:
    cfg = tactile.TactileConfig()
    data = np.array([0.0, -1e-3, 1e-4, 1e-3, 5e-3])
    out = tactile.counts(data, np.arange(5), cfg)
    assert out.dtype == np.uint16
    assert list(out) == [0, 0, 410, 4095, 4095]


def test_no_contact_reads_zero(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    mujoco.mj_resetData(model, data)
    mujoco.mj_forward(model, data)
    assert not data.sensordata[make_index(model).hands[0].tactile_adr].any()


CASES = [
    ("left", "index", "tip"),
    ("left", "index", "nail"),
    ("left", "pinky", "pad"),
    ("right", "palm", "palm"),
    ("right", "thumb", "pad"),
    ("left", "thumb", "middle"),
    ("right", "thumb", "tip"),
    ("right", "middle", "nail"),
]


@pytest.mark.parametrize(("side", "region", "name"), CASES)
def test_press_is_localised(
    scene: tuple[mujoco.MjModel, mujoco.MjData], side: str, region: str, name: str
) -> None:
    model, data = scene
    p = robot.patch(region, name)
    pad = tactile_pads.pad_layout(HandParams(), side)[robot.TACTILE_PATCHES.index(p)]
    counts = _press(model, data, side, pad, depth=0.0004)
    hit = np.flatnonzero(counts)
    assert hit.size > 0, f"no taxel of {side} {region}/{name} responded"
    assert hit.min() >= p.start and hit.max() < p.stop, f"hits {hit} outside {p}"
    other = robot.SIDES[1 - robot.SIDES.index(side)]
    ix = make_index(model)
    assert not data.sensordata[ix.hands[robot.SIDES.index(other)].tactile_adr].any()
