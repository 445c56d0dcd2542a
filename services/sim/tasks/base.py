"""The interface every simulated task implements (DESIGN §7)."""

from __future__ import annotations

from abc import ABC, abstractmethod

import mujoco
import numpy as np


class Task(ABC):
    """A scene, randomized initial conditions, a strict success test and a staged score.

    Lifecycle: `add_to_spec` while the model is built, `bind` once on the compiled model
    (caches ids so the per-step methods never look names up), then per episode `reset`, and
    `success` / `score` / `privileged_state` on any data of that model.
    """

    name: str = ""
    #: the staged score's levels and their names, lowest first (the last is success):
    #: the sim reports when an episode first reached each (`episode/stages`)
    stages: tuple[tuple[float, str], ...] = ()

    @abstractmethod
    def add_to_spec(self, spec: mujoco.MjSpec) -> None:
        """Add the task's static scene and objects."""

    @abstractmethod
    def bind(self, model: mujoco.MjModel) -> None:
        """Cache the ids the other methods need."""

    @abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Randomize the task's initial conditions (object poses) in `data`."""

    @abstractmethod
    def success(self, data: mujoco.MjData) -> bool:
        """Strict success test on the current state."""

    @abstractmethod
    def score(self, data: mujoco.MjData) -> float:
        """Staged task score in [0, 1] on the current state."""

    @abstractmethod
    def privileged_state(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Ground-truth object state for scripted operators (never shown to the policy)."""
