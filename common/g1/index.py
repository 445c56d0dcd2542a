"""RobotIndex: every address the runtime needs, looked up by name once after compiling."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common import robot

from .tactile_pads import depth_addresses


@dataclass(frozen=True)
class HandIndex:
    """Addresses of one hand. Joint arrays follow HAND_JOINTS_ONE, actuators HAND_ACTUATORS."""

    qpos: np.ndarray  # (12,) into data.qpos
    dof: np.ndarray  # (12,) into data.qvel / qfrc_*
    act: np.ndarray  # (6,) into data.ctrl / actuator_force
    force_adr: np.ndarray  # (6,) into data.sensordata (actuatorfrc sensors)
    ctrl_range: np.ndarray  # (6, 2) [rad]
    tactile_adr: np.ndarray  # (1062,) depth channels in data.sensordata; empty without tactile
    tips: np.ndarray  # (5,) site ids: little, ring, middle, index, thumb
    palm_body: int


@dataclass(frozen=True)
class RobotIndex:
    """Addresses of the body (BODY_JOINTS order) and of both hands (SIDES order)."""

    body_qpos: np.ndarray  # (29,)
    body_dof: np.ndarray  # (29,)
    body_act: np.ndarray  # (29,)
    body_ctrl_range: np.ndarray  # (29, 2) [rad]
    hands: tuple[HandIndex, HandIndex]  # left, right
    pelvis_body: int
    torso_body: int
    free_qpos: int  # qpos address of the pelvis free joint, -1 with a fixed base
    free_dof: int  # qvel address of the pelvis free joint, -1 with a fixed base
    foot_geoms: np.ndarray  # the foot contact spheres

    @property
    def lower_act(self) -> np.ndarray:
        return self.body_act[robot.LOWER]

    @property
    def upper_act(self) -> np.ndarray:
        return self.body_act[robot.UPPER]

    @property
    def joint_qpos(self) -> np.ndarray:
        """(53,) qpos addresses in state order: BODY_JOINTS then HAND_JOINTS."""
        return np.concatenate([self.body_qpos, *(h.qpos for h in self.hands)])

    @property
    def joint_dof(self) -> np.ndarray:
        return np.concatenate([self.body_dof, *(h.dof for h in self.hands)])


def _joints(model: mujoco.MjModel, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    ids = [model.joint(n).id for n in names]
    return model.jnt_qposadr[ids].copy(), model.jnt_dofadr[ids].copy()


def _hand(model: mujoco.MjModel, side: str, tactile: bool) -> HandIndex:
    qpos, dof = _joints(model, tuple(f"{side}_hand_{j}_joint" for j in robot.HAND_JOINTS_ONE))
    act = np.array([model.actuator(f"{side}_hand_{a}").id for a in robot.HAND_ACTUATORS])
    sens = [model.sensor(f"{side}_hand_{a}_force").id for a in robot.HAND_ACTUATORS]
    tips = [f"{side}_hand_{f}_tip" for f in ("little", "ring", "middle", "index", "thumb")]
    return HandIndex(
        qpos=qpos,
        dof=dof,
        act=act,
        force_adr=model.sensor_adr[sens].copy(),
        ctrl_range=model.actuator_ctrlrange[act].copy(),
        tactile_adr=depth_addresses(model, side) if tactile else np.zeros(0, np.int64),
        tips=np.array([model.site(t).id for t in tips]),
        palm_body=model.body(f"{side}_hand_palm_link").id,
    )


def make_index(model: mujoco.MjModel, tactile: bool = True) -> RobotIndex:
    """Look every name up once; raises KeyError naming the first missing element."""
    qpos, dof = _joints(model, robot.BODY_JOINTS)
    act = np.array([model.actuator(n).id for n in robot.BODY_JOINTS])
    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    pelvis = model.body("pelvis").id
    free_pelvis = [j for j in free if model.jnt_bodyid[j] == pelvis]
    feet = [
        g
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        and model.body(model.geom_bodyid[g]).name.endswith("ankle_roll_link")
    ]
    return RobotIndex(
        body_qpos=qpos,
        body_dof=dof,
        body_act=act,
        body_ctrl_range=model.actuator_ctrlrange[act].copy(),
        hands=(_hand(model, "left", tactile), _hand(model, "right", tactile)),
        pelvis_body=pelvis,
        torso_body=model.body("torso_link").id,
        free_qpos=int(model.jnt_qposadr[free_pelvis[0]]) if free_pelvis else -1,
        free_dof=int(model.jnt_dofadr[free_pelvis[0]]) if free_pelvis else -1,
        foot_geoms=np.array(feet),
    )
