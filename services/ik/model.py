"""The IK's MuJoCo model: the sim's G1 spec with the robot frame at the world origin.

`build_ik_model()` compiles `common.g1.model.build_spec(G1ModelConfig(fixed_base=True))`
(the same G1, hands and joint limits the sim uses) with three changes that only the IK sees:

- the pelvis sits at the world origin, so world coordinates *are* the robot frame (the
  pelvis frame: x forward, y left, z up);
- the 24 finger joints and their couplings are removed (fingers rigid and open): they do not
  move the wrist frame, and without them the QP has 29 dofs instead of 53;
- the hand boxes get the body's collision class, so that mink's collision limit (which
  honours contype/conaffinity) considers hand-vs-body pairs; the sim keeps hands and body
  apart in physics, the IK must not.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from common import robot
from common.g1.model import G1ModelConfig, build_spec, strip_fingers

#: The controlled frame of each arm: the hand's palm frame H (see docs/sim.md).
WRIST_BODY = {side: f"{side}_hand_palm_link" for side in robot.SIDES}
_FOREARM = ("elbow", "wrist_roll", "wrist_pitch", "wrist_yaw")
_THIGH = ("hip_yaw",)  # the thigh link
#: Hand boxes used for collision avoidance: palm, distal links, thumb (open hand, rigid).
_HAND = ("palm", "little_2", "ring_2", "middle_2", "index_2", "thumb_2", "thumb_4")


class IKModel(NamedTuple):
    """The compiled IK model and the addresses the solver reads it by."""

    model: mujoco.MjModel
    body_qpos: np.ndarray  # (29,) qpos addresses in BODY_JOINTS order
    arm_dof: np.ndarray  # (14,) dof addresses of the arm joints (UPPER order)
    frozen_dof: np.ndarray  # every other dof (legs, waist): read from the measured state
    arm_range: np.ndarray  # (14, 2) joint limits [rad]
    wrist_body: tuple[int, int]  # body ids of the controlled frames, left then right
    arm_geoms: tuple[tuple[int, ...], tuple[int, ...]]  # hand + forearm collision geoms
    body_geoms: tuple[int, ...]  # pelvis, torso and thigh collision geoms


def _collision_geoms(model: mujoco.MjModel, bodies: list[str]) -> tuple[int, ...]:
    ids = {model.body(b).id for b in bodies}
    return tuple(
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] in ids and (model.geom_contype[g] or model.geom_conaffinity[g])
    )


def build_ik_model(cfg: G1ModelConfig | None = None) -> IKModel:
    """Compile the IK model (about 1 s, visual meshes are cached per process)."""
    cfg = cfg or G1ModelConfig(fixed_base=True, tactile=False)
    if not cfg.fixed_base:
        raise ValueError("build_ik_model needs G1ModelConfig(fixed_base=True)")
    spec = build_spec(cfg)
    strip_fingers(spec)
    spec.body("pelvis").pos = (0.0, 0.0, 0.0)
    model = spec.compile()
    joints = [model.joint(n).id for n in robot.BODY_JOINTS]
    arm = joints[robot.UPPER]
    arm_dof = model.jnt_dofadr[arm].copy()
    for g in range(model.ngeom):  # hand boxes join the body's collision class (IK only)
        if "_hand_" in model.body(model.geom_bodyid[g]).name and model.geom_contype[g]:
            model.geom_contype[g], model.geom_conaffinity[g] = 1, 1
    arm_geoms = tuple(
        _collision_geoms(
            model,
            [f"{side}_{link}_link" for link in _FOREARM]
            + [f"{side}_hand_{link}_link" for link in _HAND],
        )
        for side in robot.SIDES
    )
    thighs = [f"{side}_{link}_link" for side in robot.SIDES for link in _THIGH]
    return IKModel(
        model=model,
        body_qpos=model.jnt_qposadr[joints].copy(),
        arm_dof=arm_dof,
        frozen_dof=np.setdiff1d(np.arange(model.nv), arm_dof),
        arm_range=model.jnt_range[arm].copy(),
        wrist_body=(model.body(WRIST_BODY["left"]).id, model.body(WRIST_BODY["right"]).id),
        arm_geoms=(arm_geoms[0], arm_geoms[1]),
        body_geoms=_collision_geoms(model, ["pelvis", "torso_link", *thighs]),
    )
