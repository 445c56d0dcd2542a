"""What every LBC backend sees (`Proprio`) and offers (`Backend`)."""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import numpy as np

from common import robot
from common.commands import Command


class Proprio(NamedTuple):
    """The measured state an LBC backend reads, SI units, frames as in `state/base`.

    q, dq: (29,) body joints in BODY_JOINTS order [rad], [rad/s]; base_*: the pelvis
    (position and w x y z quaternion in the world, linear velocity in the world, angular
    velocity in the pelvis frame); gravity: projected gravity in the pelvis frame;
    torso_quat: torso_link orientation in the world (w x y z).
    """

    q: np.ndarray
    dq: np.ndarray
    base_pos: np.ndarray
    base_quat: np.ndarray
    base_lin_vel: np.ndarray
    base_ang_vel: np.ndarray
    gravity: np.ndarray
    torso_quat: np.ndarray

    @classmethod
    def from_messages(cls, joints: Any, base: Any) -> Proprio:
        """From a `JointState` (53 joints) and a `BaseState` message."""
        n = robot.N_BODY
        return cls(
            q=np.array(joints.q[:n], np.float64),
            dq=np.array(joints.dq[:n], np.float64),
            base_pos=np.array(base.pos, np.float64),
            base_quat=np.array(base.quat, np.float64),
            base_lin_vel=np.array(base.lin_vel, np.float64),
            base_ang_vel=np.array(base.ang_vel, np.float64),
            gravity=np.array(base.gravity, np.float64),
            torso_quat=np.array(base.torso_quat, np.float64),
        )

    @classmethod
    def from_sim(cls, s: Any) -> Proprio:
        """From a `services.sim.state.SimState`."""
        n = robot.N_BODY
        return cls(
            s.q[:n].copy(), s.dq[:n].copy(), s.base_pos, s.base_quat, s.base_lin_vel,
            s.base_ang_vel, s.projected_gravity, s.torso_quat,
        )  # fmt: skip


class Backend(Protocol):
    """An LBC backend: 50 Hz, one command and one measured state in, 15 targets out."""

    name: str

    def reset(self, p: Proprio) -> None:
        """Forget all internal state and start from the measured state `p`."""

    def act(self, cmd: Command, p: Proprio) -> np.ndarray:
        """(15,) lower-body position targets [rad] in BODY_JOINTS[LOWER] order."""
        ...

    def detail(self) -> str:
        """One line for `htd ps`."""
        ...
