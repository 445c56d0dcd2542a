"""Tactile pads of the generated hand: 17 per hand, 1062 taxels, in the flat order of
`common.robot.TACTILE_PATCHES`.

Each pad is one MuJoCo 3.17 `tactile` sensor. That sensor takes a mesh whose vertices are the
taxels (positions in the frame of the geom it names) and writes, per vertex, the penetration
depth [m] of any geom touching the sensor's body into that vertex, then two slip channels
(sensordata layout: channel-major, 3 x n). We carry each pad's taxel grid as a flat mesh on a
non-colliding geom of the link, so the mesh frame is the geom frame and the taxels sit exactly
on the face of the link's collision box. Depth to counts is the sim's (`services.sim.tactile`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common import robot

from .hand import FINGERS, HandParams, Vec3, body_name, mirror_vec

_REGION_FINGER = dict(zip(robot.TACTILE_REGIONS[:4], FINGERS, strict=True))


@dataclass(frozen=True)
class Pad:
    """Placement of one patch on a link, in the link frame.

    Taxel (i, j) of the rows x cols grid sits at
    centre + row_dir * (i + 0.5 - rows / 2) * row_len / rows
           + col_dir * (j + 0.5 - cols / 2) * col_len / cols; flat index = i * cols + j.
    """

    patch: robot.Patch
    link: str
    centre: Vec3
    normal: Vec3
    row_dir: Vec3
    col_dir: Vec3
    row_len: float
    col_len: float

    def taxels(self) -> np.ndarray:
        """Taxel positions in the link frame, (rows * cols, 3), [m], in flat order."""
        p = self.patch
        i = (np.arange(p.rows) + 0.5 - p.rows / 2) * self.row_len / p.rows
        j = (np.arange(p.cols) + 0.5 - p.cols / 2) * self.col_len / p.cols
        ii, jj = np.meshgrid(i, j, indexing="ij")
        pts = np.asarray(self.centre) + ii.reshape(-1, 1) * np.asarray(self.row_dir)
        return pts + jj.reshape(-1, 1) * np.asarray(self.col_dir)


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
_NX, _NY = (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)


def _finger_pads(params: HandParams, side: str, region: str) -> dict[str, tuple]:
    fp = params.fingers[FINGERS.index(_REGION_FINGER[region])]
    (lp, wp, tp), (ld, wd, td) = fp.proximal, fp.distal
    f = _REGION_FINGER[region]
    l1, l2 = body_name(side, f"{f}_1"), body_name(side, f"{f}_2")
    return {
        "tip": (l2, (ld, 0.0, 0.0), _X, _Z, _Y, 0.8 * td, 0.8 * wd),
        "nail": (l2, (ld / 2, 0.0, td / 2), _Z, _NX, _Y, 0.9 * ld, 0.85 * wd),
        "pad": (l1, (lp / 2, 0.0, tp / 2), _Z, _NX, _Y, 0.9 * lp, 0.85 * wp),
    }


def _thumb_pads(params: HandParams, side: str) -> dict[str, tuple]:
    (l2, w2, t2), (l3, w3, t3), (l4, w4, t4) = params.thumb[1:]
    b2, b3, b4 = (body_name(side, f"thumb_{k}") for k in (2, 3, 4))
    return {  # the grasping face of the thumb is its -y face (left-hand coordinates)
        "tip": (b4, (l4, 0.0, 0.0), _X, _NY, _Z, 0.8 * w4, 0.8 * t4),
        "nail": (b4, (l4 / 2, -w4 / 2, 0.0), _NY, _NX, _Z, 0.9 * l4, 0.85 * t4),
        "middle": (b3, (l3 / 2, -w3 / 2, 0.0), _NY, _NX, _Z, 0.8 * l3, 0.8 * t3),
        "pad": (b2, (l2 / 2, -w2 / 2, 0.0), _NY, _NX, _Z, 0.9 * l2, 0.85 * t2),
    }


def pad_layout(params: HandParams, side: str) -> tuple[Pad, ...]:
    """The 17 pads of one hand in TACTILE_PATCHES order (mirrored for the right hand)."""
    s = 1.0 if side == "left" else -1.0
    length, width, thick = params.palm
    palm = (body_name(side, "palm"), (0.55 * length, 0.0, thick / 2), _Z, _NX, _Y,
            0.75 * length, 0.85 * width)  # fmt: skip
    out = []
    for p in robot.TACTILE_PATCHES:
        if p.region == "palm":
            link, c, n, r, u, rl, cl = palm
        elif p.region == "thumb":
            link, c, n, r, u, rl, cl = _thumb_pads(params, side)[p.name]
        else:
            link, c, n, r, u, rl, cl = _finger_pads(params, side, p.region)[p.name]
        m = [mirror_vec(v, s) for v in (c, n, r, u)]
        out.append(Pad(p, link, m[0], m[1], m[2], m[3], rl, cl))
    return tuple(out)


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    a = (np.arange(rows - 1)[:, None] * cols + np.arange(cols - 1)[None, :]).ravel()
    return np.stack([a, a + cols + 1, a + 1, a, a + cols, a + cols + 1], 1).reshape(-1, 3)


def sensor_name(side: str, patch: robot.Patch) -> str:
    return f"{side}_tactile_{patch.region}_{patch.name}"


def add_tactile(spec: mujoco.MjSpec, side: str, params: HandParams) -> None:
    """Add the 17 pads of one hand (taxel meshes, carrier geoms, tactile sensors) to `spec`."""
    for pad in pad_layout(params, side):
        name = sensor_name(side, pad.patch)
        spec.add_mesh(
            name=f"{name}_taxels",
            uservert=pad.taxels().ravel().tolist(),
            userface=_grid_faces(pad.patch.rows, pad.patch.cols).ravel().tolist(),
            inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
        )
        spec.body(pad.link).add_geom(
            name=f"{name}_geom", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_taxels",
            contype=0, conaffinity=0, density=0.0, mass=0.0, group=5,
        )  # fmt: skip
        spec.add_sensor(
            name=name, type=mujoco.mjtSensor.mjSENS_TACTILE,
            objtype=mujoco.mjtObj.mjOBJ_MESH, objname=f"{name}_taxels",
            reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=f"{name}_geom",
        )  # fmt: skip


def depth_addresses(model: mujoco.MjModel, side: str) -> np.ndarray:
    """sensordata indices of the 1062 depth channels of one hand, in flat order."""
    out = []
    for p in robot.TACTILE_PATCHES:
        sid = model.sensor(sensor_name(side, p)).id
        if model.sensor_dim[sid] != 3 * p.size:
            raise ValueError(f"tactile sensor {sensor_name(side, p)} has dim "
                             f"{model.sensor_dim[sid]}, expected {3 * p.size}")  # fmt: skip
        out.append(model.sensor_adr[sid] + np.arange(p.size))
    return np.concatenate(out)
