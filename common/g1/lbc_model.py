"""The LBC's own MuJoCo model: the sim's G1 (same spec, masses and limits) with rigid hands.

`build_lbc_model()` compiles `common.g1.model.build_spec` with a free base and removes
the 24 finger joints, their couplings and every sensor, so qpos = 7 (free base) + 29 body
joints and nv = 35. The hands' masses stay (fingers rigid, open). The model-based LBC and
the LBC training env (`hands="rigid"`) both use it.
"""

from __future__ import annotations

from typing import Final, NamedTuple

import mujoco
import numpy as np

from common import robot

from .model import G1ModelConfig, build_spec, strip_fingers

FEET = ("left_ankle_roll_link", "right_ankle_roll_link")


class Foot(NamedTuple):
    """One foot: its body, the sole centre and the sole rectangle in the body frame [m]."""

    body: int
    sole: np.ndarray  # (3,) sole centre (on the ground plane) in the foot frame
    half: np.ndarray  # (2,) half length (x) and half width (y) of the sole rectangle


class LBCModel(NamedTuple):
    model: mujoco.MjModel
    body_qpos: np.ndarray  # (29,) BODY_JOINTS order
    body_dof: np.ndarray  # (29,)
    feet: tuple[Foot, Foot]  # left, right
    pelvis: int
    torso: int
    mass: float  # total [kg]


def _foot(model: mujoco.MjModel, name: str) -> Foot:
    body = model.body(name).id
    geoms = [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
    ]
    pts = model.geom_pos[geoms]  # foot contact spheres in the foot frame
    radius = float(model.geom_size[geoms[0], 0])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    sole = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - radius])
    return Foot(body, sole, (hi[:2] - lo[:2]) / 2)


#: Joint-range margin of the lower joints in the LBC model [rad], leg order then waist: the
#: IK keeps this far from the sim's limits, so that the torque feed-forward (an offset of the
#: position target) is not lost to the target clamp at the limit.
LOWER_MARGIN: Final = (*(0.05, 0.05, 0.05, 0.1, 0.1, 0.05) * 2, 0.05, 0.03, 0.03)


def build_lbc_model(margin: tuple[float, ...] = LOWER_MARGIN) -> LBCModel:
    """Compile the LBC model (about 1 s; visual meshes are cached per process). The 15
    lower joints' ranges are shrunk by `margin` [rad] on each side."""
    spec = build_spec(G1ModelConfig(fixed_base=False, tactile=False))
    strip_fingers(spec)
    model = spec.compile()
    ids = [model.joint(n).id for n in robot.BODY_JOINTS]
    lower = ids[robot.LOWER]
    model.jnt_range[lower] += np.array(margin)[:, None] * np.array([1.0, -1.0])
    return LBCModel(
        model=model,
        body_qpos=model.jnt_qposadr[ids].copy(),
        body_dof=model.jnt_dofadr[ids].copy(),
        feet=(_foot(model, FEET[0]), _foot(model, FEET[1])),
        pelvis=model.body("pelvis").id,
        torso=model.body("torso_link").id,
        mass=float(model.body_subtreemass[0]),
    )


def set_state(
    lm: LBCModel, data: mujoco.MjData, q: np.ndarray, base_pos: np.ndarray, base_quat: np.ndarray
) -> None:
    """Write a body configuration (29 joints + pelvis pose) into `data.qpos`."""
    data.qpos[0:3] = base_pos
    data.qpos[3:7] = base_quat
    data.qpos[lm.body_qpos] = q


def foot_pose(lm: LBCModel, data: mujoco.MjData, side: int) -> tuple[np.ndarray, np.ndarray]:
    """World position of the sole centre and world rotation of foot `side` (0 left)."""
    f = lm.feet[side]
    rot = data.xmat[f.body].reshape(3, 3)
    return data.xpos[f.body] + rot @ f.sole, rot.copy()
