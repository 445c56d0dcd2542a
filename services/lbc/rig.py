"""The bench rig: one free-base robot (a `Physics`, no bus, no task) driven in-process by an
LBC backend, 4 physics steps per 50 Hz tick, as the tracking bench (`bench.py`) and the
stable-range sweep (`ranges.py`) run it.
"""

from __future__ import annotations

from typing import Any

from common.commands import Command
from common.g1.rates import PHYSICS_PER_CONTROL

from .backend import Backend
from .metrics import StepErrors, step_errors

STEPS_PER_TICK = PHYSICS_PER_CONTROL  # 200 Hz physics / 50 Hz control


def make_backend(
    name: str, checkpoint: str, lm: Any, model: dict[str, Any] | None = None
) -> Backend:
    """The backend under test; `model`: ModelBackendConfig overrides (`--model KEY=VALUE`)."""
    if name == "rl":
        from .rl import RLBackend

        return RLBackend(checkpoint)
    from .model_based import ModelBasedLBC

    return ModelBasedLBC(model_config(model or {}), lm=lm)


def model_config(over: dict[str, Any]) -> Any:
    """ModelBackendConfig with `over` applied; a wrong key or value raises ConfigError."""
    from common.config import from_dict

    from .model_config import ModelBackendConfig

    return from_dict(ModelBackendConfig, over, prefix="--model ")


def free_base_sim() -> Any:
    """A fresh free-base Physics (no tactile, no task), as every bench robot uses."""
    from common.g1.model import G1ModelConfig
    from services.sim.physics import Physics, PhysicsConfig

    return Physics(PhysicsConfig(model=G1ModelConfig(fixed_base=False, tactile=False), task=None))


def lbc_model(backend: str) -> Any:
    """The model backend's kinematic model (shared by a worker's robots); None for rl."""
    from common.g1.lbc_model import build_lbc_model

    return build_lbc_model() if backend == "model" else None


def sim_errors(sim: Any, s: Any, cmd: Command) -> StepErrors:
    """`step_errors` of the sim's state `s` (a SimState) against `cmd`."""
    return step_errors(cmd.as_array(), s.base_quat, s.base_lin_vel, s.base_ang_vel,
                       s.torso_quat, float(sim.data.xpos[sim.index.torso_body, 2]))  # fmt: skip
