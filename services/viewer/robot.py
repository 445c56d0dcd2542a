"""The robot in rerun: the sim's own MuJoCo model, posed from state/joints + state/base.

Each body with visible geoms is one entity `robot/<body name>`; its geoms are children
`robot/<body>/geom_<k>` logged once as static shapes (boxes, spheres, capsules, cylinders,
ellipsoids) or static `Mesh3D`s (the model's decimated visual meshes), each with a static
geom-in-body transform. Per frame only the bodies' world transforms are logged
(`rr.Transform3D`, translation + quaternion), from `mj_kinematics` on the state.
Collision-only geoms (group 3), tactile carriers (group 5) and planes are not drawn.
"""

from __future__ import annotations

import logging
from typing import Final

import mujoco
import numpy as np
import rerun as rr

from common.g1.index import RobotIndex
from common.robot import N_JOINTS

log = logging.getLogger("htd.viewer")

VISIBLE_GROUPS: Final = (0, 1, 2)  # MuJoCo geom groups drawn (3: collision, 5: tactile)
ROOT: Final = "robot"


def xyzw(wxyz: np.ndarray) -> np.ndarray:
    """MuJoCo's w x y z quaternion(s) as rerun's x y z w."""
    q = np.asarray(wxyz, np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def vertex_normals(vert: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Area-weighted per-vertex normals (unit; zero for unused vertices)."""
    v0, v1, v2 = (vert[face[:, k]] for k in range(3))
    fn = np.cross(v1 - v0, v2 - v0)
    n = np.zeros_like(vert)
    for k in range(3):
        np.add.at(n, face[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def geom_archetype(model: mujoco.MjModel, g: int) -> rr.AsComponents | None:
    """The rerun shape of one geom in its own frame, or None if it is not drawn."""
    gtype = int(model.geom_type[g])
    size = model.geom_size[g]
    rgba = model.geom_rgba[g]
    if model.geom_matid[g] >= 0:
        rgba = model.mat_rgba[model.geom_matid[g]]
    color = (np.clip(rgba, 0, 1) * 255).round().astype(np.uint8)
    solid = rr.components.FillMode.Solid
    G = mujoco.mjtGeom
    if gtype == G.mjGEOM_MESH:
        m = int(model.geom_dataid[g])
        va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
        fa, fnum = model.mesh_faceadr[m], model.mesh_facenum[m]
        vert = np.asarray(model.mesh_vert[va : va + vn], np.float32)
        face = np.asarray(model.mesh_face[fa : fa + fnum], np.uint32)
        return rr.Mesh3D(
            vertex_positions=vert,
            triangle_indices=face,
            vertex_normals=vertex_normals(vert, face),
            albedo_factor=color,
        )
    if gtype == G.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size[:3]], colors=[color], fill_mode=solid)
    if gtype == G.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[color], fill_mode=solid)
    if gtype == G.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(half_sizes=[size[:3]], colors=[color], fill_mode=solid)
    if gtype == G.mjGEOM_CAPSULE:  # rerun's capsule runs from the origin along +z
        r, h = float(size[0]), float(size[1])
        return rr.Capsules3D(lengths=[2 * h], radii=[r], translations=[[0, 0, -h]], colors=[color])
    if gtype == G.mjGEOM_CYLINDER:  # rerun's cylinder is centred, along z
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[color])
    return None


class RobotVisual:
    """Poses the model from joint and base state and logs it (static shapes once)."""

    def __init__(self, model: mujoco.MjModel, index: RobotIndex, root: str = ROOT) -> None:
        self.model = model
        self.index = index
        self.data = mujoco.MjData(model)
        self.root = root
        self._qpos_adr = index.joint_qpos  # (53,) state order
        self.geoms: dict[int, list[int]] = {}  # body id -> drawn geom ids
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if b == 0 or int(model.geom_group[g]) not in VISIBLE_GROUPS:
                continue
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            self.geoms.setdefault(b, []).append(g)
        self.bodies = sorted(self.geoms)
        self.paths = {b: f"{root}/{model.body(b).name}" for b in self.bodies}
        self._ids = {model.body(b).name: b for b in range(model.nbody)}
        mujoco.mj_kinematics(model, self.data)

    @classmethod
    def build(cls) -> RobotVisual:
        """The sim's default model (common.g1.model.build_model), without tactile."""
        from common.g1.model import G1ModelConfig, build_model

        model, index = build_model(G1ModelConfig(tactile=False))
        return cls(model, index)

    def log_static(self, rec: rr.RecordingStream) -> int:
        """Log every drawn geom once (static). Returns the number of geoms logged."""
        n = 0
        for b in self.bodies:
            for k, g in enumerate(self.geoms[b]):
                arch = geom_archetype(self.model, g)
                if arch is None:
                    continue
                path = f"{self.paths[b]}/geom_{k}"
                q = rr.Quaternion(xyzw=xyzw(self.model.geom_quat[g]))
                tf = rr.Transform3D(translation=self.model.geom_pos[g], quaternion=q)
                rec.log(path, tf, arch, static=True)
                n += 1
        return n

    def set_state(
        self, q: np.ndarray, base_pos: np.ndarray | None, base_quat: np.ndarray | None
    ) -> None:
        """Set the 53 joint positions [rad] (state order) and the pelvis pose (world, w x y z)
        and run the kinematics."""
        if q.shape != (N_JOINTS,):
            raise ValueError(f"joint positions: shape {q.shape}, expected ({N_JOINTS},)")
        qpos = self.data.qpos
        qpos[self._qpos_adr] = q
        f = self.index.free_qpos
        if f >= 0 and base_pos is not None and base_quat is not None:
            qpos[f : f + 3] = base_pos
            qpos[f + 3 : f + 7] = base_quat
        mujoco.mj_kinematics(self.model, self.data)

    def log_poses(self, rec: rr.RecordingStream) -> None:
        """Log each body's world transform at the recording's current time."""
        xpos, xquat = self.data.xpos, xyzw(self.data.xquat)
        for b in self.bodies:
            q = rr.Quaternion(xyzw=xquat[b])
            rec.log(self.paths[b], rr.Transform3D(translation=xpos[b], quaternion=q))

    def body_in_pelvis(self, body: str) -> np.ndarray:
        """Position [m] of `body` in the pelvis frame (the robot frame of cmd/wrist)."""
        b = self._ids[body]
        p = self.index.pelvis_body
        R = self.data.xmat[p].reshape(3, 3)
        return R.T @ (self.data.xpos[b] - self.data.xpos[p])
