"""MJCF (MjSpec) of the generated hand: bodies, joints, boxes, couplings, actuators, sensors.

Reads the kinematic description of `common.g1.hand`; see there for frames and units.
"""

from __future__ import annotations

import mujoco

from common import robot

from .hand import HandParams, Quat, Vec3, hand_links, hand_tips, joint_name
from .rates import PHYSICS_DT

# Collision classes: hand geoms touch the world and objects but not each other or the body.
CONTYPE_HAND, CONAFFINITY_HAND = 2, 0


def add_hand(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    side: str,
    params: HandParams,
    pos: Vec3 = (0.0, 0.0, 0.0),
    quat: Quat = (1.0, 0.0, 0.0, 0.0),
) -> None:
    """Add one hand under `parent`, with H at pos/quat in the parent frame.

    Adds bodies, joints, box geoms, tip sites, coupling equalities, the 6 position actuators
    (HAND_ACTUATORS order) and one actuator-force sensor per actuator.
    """
    if spec.compiler.degree:
        raise ValueError("add_hand needs a spec in radians (spec.compiler.degree = False)")
    bodies: dict[str, mujoco.MjsBody] = {}
    for link in hand_links(params, side):
        up = bodies.get(link.parent, parent)
        at, rot = (pos, quat) if not link.parent else (link.pos, link.quat)
        body = up.add_body(name=link.name, pos=at, quat=rot)
        bodies[link.name] = body
        if link.joint:
            body.add_joint(
                name=link.joint,
                type=mujoco.mjtJoint.mjJNT_HINGE,
                axis=link.axis,
                range=link.range,
                armature=params.armature,
                frictionloss=params.frictionloss,
                damping=params.damping,
                limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            )
        body.add_geom(
            name=link.name.removesuffix("_link") + "_col",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=link.box_half,
            pos=link.box_pos,
            mass=link.mass,
            contype=CONTYPE_HAND,
            conaffinity=CONAFFINITY_HAND,
            condim=4,
            group=2,
            rgba=(0.15, 0.15, 0.17, 1.0),
        )
    for tip in hand_tips(params, side):
        bodies[tip.link].add_site(name=tip.name, pos=tip.pos, size=(0.003, 0, 0), group=5)
    _add_coupling(spec, side, params)
    _add_actuators(spec, side, params)


def _add_coupling(spec: mujoco.MjSpec, side: str, params: HandParams) -> None:
    for follower, leader, ratio in robot.HAND_COUPLINGS:
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_JOINT,
            name=f"{side}_hand_{follower}_couple",
            name1=joint_name(side, follower),
            name2=joint_name(side, leader),
            data=[0.0, ratio] + [0.0] * (mujoco.mjNEQDATA - 2),
            solref=params.couple_solref,
        )


def _add_actuators(spec: mujoco.MjSpec, side: str, params: HandParams) -> None:
    for act, joint, rng in zip(
        robot.HAND_ACTUATORS, robot.HAND_ACT_JOINTS, robot.HAND_ACT_RANGE, strict=True
    ):
        limit = params.thumb_force if joint.startswith("thumb") else params.finger_force
        a = spec.add_actuator(
            name=f"{side}_hand_{act}",
            target=joint_name(side, joint),
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
        )
        a.set_to_position(kp=params.kp, kv=params.kv)
        a.ctrlrange, a.ctrllimited = rng, mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange, a.forcelimited = (-limit, limit), mujoco.mjtLimited.mjLIMITED_TRUE
        spec.add_sensor(
            name=f"{side}_hand_{act}_force",
            type=mujoco.mjtSensor.mjSENS_ACTUATORFRC,
            objtype=mujoco.mjtObj.mjOBJ_ACTUATOR,
            objname=f"{side}_hand_{act}",
        )


def hand_spec(side: str, params: HandParams | None = None) -> mujoco.MjSpec:
    """A stand-alone spec of one hand with H fixed at the world origin (for tests and tools)."""
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.timestep = PHYSICS_DT
    add_hand(spec, spec.worldbody, side, params or HandParams())
    return spec
