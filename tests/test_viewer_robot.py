"""The robot visual: the sim's model posed from state, geoms as rerun shapes."""

from pathlib import Path

import mujoco
import numpy as np
import pytest
import rerun as rr

from common.robot import BODY_JOINTS, N_JOINTS
from services.viewer.robot import RobotVisual, geom_archetype, vertex_normals, xyzw


@pytest.fixture(scope="module")
def robot() -> RobotVisual:
    return RobotVisual.build()


def test_state_poses_the_bodies(robot: RobotVisual) -> None:
    q = np.zeros(N_JOINTS)
    robot.set_state(q, np.array([1.0, 2.0, 0.7]), np.array([1.0, 0, 0, 0]))
    pelvis = robot.index.pelvis_body
    np.testing.assert_allclose(robot.data.xpos[pelvis], [1.0, 2.0, 0.7])
    wrist0 = robot.body_in_pelvis("left_hand_palm_link")
    q[BODY_JOINTS.index("left_elbow_joint")] = 1.0
    robot.set_state(q, np.array([5.0, 0.0, 0.7]), np.array([1.0, 0, 0, 0]))
    wrist1 = robot.body_in_pelvis("left_hand_palm_link")
    assert np.linalg.norm(wrist1 - wrist0) > 0.05  # the elbow moved the hand
    # in the pelvis frame: moving and turning the base does not change it
    yaw90 = np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    robot.set_state(q, np.array([-3.0, 1.0, 0.5]), yaw90)
    np.testing.assert_allclose(robot.body_in_pelvis("left_hand_palm_link"), wrist1, atol=1e-9)
    with pytest.raises(ValueError, match="53"):
        robot.set_state(np.zeros(3), None, None)


def test_every_drawn_body_is_logged_with_its_geoms(robot: RobotVisual, tmp_path: Path) -> None:
    rec = rr.RecordingStream("test")
    out = tmp_path / "robot.rrd"
    rec.set_sinks(rr.FileSink(out))
    n = robot.log_static(rec)
    robot.log_poses(rec)
    rec.flush()
    rec.disconnect()
    assert len(robot.bodies) == 56 and n == sum(len(g) for g in robot.geoms.values())
    ents = {c.entity_path for c in rr.chunk.RrdReader(out).stream()}
    for b in robot.bodies:
        assert f"/{robot.paths[b]}" in ents
        assert f"/{robot.paths[b]}/geom_0" in ents
    # collision-only geoms (group 3) are not drawn
    drawn = {g for gs in robot.geoms.values() for g in gs}
    assert all(robot.model.geom_group[g] != 3 for g in drawn)


def test_primitive_geoms_become_rerun_shapes() -> None:
    xml = """<mujoco><worldbody><body>
      <geom type="box" size=".1 .2 .3"/><geom type="sphere" size=".1"/>
      <geom type="capsule" size=".05 .2"/><geom type="cylinder" size=".05 .2"/>
      <geom type="ellipsoid" size=".1 .2 .3"/><geom type="plane" size="1 1 .1"/>
    </body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    kinds = [type(geom_archetype(m, g)).__name__ for g in range(m.ngeom)]
    assert kinds == ["Boxes3D", "Ellipsoids3D", "Capsules3D", "Cylinders3D", "Ellipsoids3D",
                     "NoneType"]  # fmt: skip


def test_helpers() -> None:
    np.testing.assert_array_equal(xyzw(np.array([1.0, 2, 3, 4])), [2, 3, 4, 1])
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    np.testing.assert_allclose(vertex_normals(v, np.array([[0, 1, 2]])), [[0, 0, 1]] * 3)
