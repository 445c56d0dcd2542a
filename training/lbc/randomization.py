"""Domain randomization (paper appendix, Table "Domain randomizations") and observation noise.

Per robot, drawn at each reset; `Randomizer.world_fields` gives every robot's model fields,
which the physics engine applies (physics.py: the MuJoCo loop writes a robot's row into its
thread's copy of the MjModel right before that robot steps, MuJoCo Warp holds per-world
model arrays):

| paper | here |
|---|---|
| static friction [0.6, 1.0], dynamic [0.4, 0.8] | one sliding coefficient, [0.4, 1.0], all geoms |
| restitution [0, 0.005] | not modelled (MuJoCo's soft contacts have none; 0.005 is ~0) |
| base mass [-5, 5] kg | added to the pelvis body |
| (ours) centre of mass | pelvis and torso COM offsets, +-2.5 cm per axis |
| (ours) motor strength | effort limit and PD scaled together, [0.9, 1.1] per lower joint |
| (ours) PD gains | kp and kd scaled, [0.9, 1.1] each, per lower joint |
| (ours) pushes | base velocity kick +-0.5 m/s (xy) every 5-10 s |
| obs noise | uniform: ang vel +-0.2 rad/s, gravity +-0.05, q +-0.01 rad, dq +-1.5 rad/s |

With `RandomizationConfig(enabled=False)` every robot runs the nominal model, no pushes,
no noise (tests, evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from .physics import WORLD_FIELDS as _FIELDS  # the fields `world_fields` returns


@dataclass(frozen=True)
class RandomizationConfig:
    enabled: bool = True
    friction: tuple[float, float] = (0.4, 1.0)
    base_mass: tuple[float, float] = (-5.0, 5.0)  # [kg]
    com_offset: float = 0.025  # [m], per axis
    motor_strength: tuple[float, float] = (0.9, 1.1)
    kp_scale: tuple[float, float] = (0.9, 1.1)
    kd_scale: tuple[float, float] = (0.9, 1.1)
    push_interval_s: tuple[float, float] = (5.0, 10.0)
    push_vel: float = 0.5  # [m/s]
    noise: bool = True
    noise_ang_vel: float = 0.2
    noise_gravity: float = 0.05
    noise_q: float = 0.01
    noise_dq: float = 1.5

    def __post_init__(self) -> None:
        for name in ("friction", "base_mass", "motor_strength", "kp_scale", "kd_scale",
                     "push_interval_s"):  # fmt: skip
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"RandomizationConfig.{name}: low {lo} > high {hi}")


class Randomizer:
    """Per-robot physics parameters over one shared model (see `world_fields`)."""

    def __init__(self, cfg: RandomizationConfig, model: mujoco.MjModel, n: int,
                 lower_act: np.ndarray, bodies: np.ndarray) -> None:  # fmt: skip
        self.cfg, self.model, self.n = cfg, model, n
        self.act = lower_act
        self.bodies = bodies  # pelvis, torso: the COM-offset bodies; [0] gets the mass
        self.nominal = {
            "friction": model.geom_friction[:, 0].copy(),
            "mass": model.body_mass[bodies[0]].copy(),
            "ipos": model.body_ipos[bodies].copy(),
            "kp": model.actuator_gainprm[lower_act, 0].copy(),
            "kd": -model.actuator_biasprm[lower_act, 2].copy(),
            "force": model.actuator_forcerange[lower_act].copy(),
        }
        chain, body = [], int(bodies[0])
        while True:  # the mass body, its parent, ... up to the world body
            chain.append(body)
            if body == 0:
                break
            body = int(model.body_parentid[body])
        self._mass_chain = np.array(chain)
        self._base = {name: getattr(model, name).copy() for name in _FIELDS}  # nominal, whole
        self._fields: dict[str, np.ndarray] | None = None
        self._dirty = np.ones(n, bool)
        k = len(lower_act)
        self.friction = np.full(n, float(np.median(self.nominal["friction"])))
        self.mass_delta = np.zeros(n)
        self.com = np.zeros((n, len(bodies), 3))
        self.strength = np.ones((n, k))
        self.kp = np.ones((n, k)) * self.nominal["kp"]
        self.kd = np.ones((n, k)) * self.nominal["kd"]

    def draw(self, rng: np.random.Generator, ids: np.ndarray) -> None:
        """New parameters for robots `ids` (at their reset)."""
        c, m = self.cfg, len(ids)
        if not c.enabled:
            return
        k = len(self.act)
        self.friction[ids] = rng.uniform(*c.friction, size=m)
        self.mass_delta[ids] = rng.uniform(*c.base_mass, size=m)
        self.com[ids] = rng.uniform(-c.com_offset, c.com_offset, size=(m, len(self.bodies), 3))
        self._dirty[ids] = True
        self.strength[ids] = rng.uniform(*c.motor_strength, size=(m, k))
        s = self.strength[ids]
        self.kp[ids] = self.nominal["kp"] * rng.uniform(*c.kp_scale, size=(m, k)) * s
        self.kd[ids] = self.nominal["kd"] * rng.uniform(*c.kd_scale, size=(m, k)) * s

    def world_fields(self) -> dict[str, np.ndarray]:
        """Every robot's randomized model fields, whole: {field name: (N, *field shape)}, for
        the physics engines (the MuJoCo loop writes row i into its thread's model copy
        before robot i steps; MuJoCo Warp keeps them as per-world model arrays). {} when
        disabled. The arrays are kept and only the rows of robots drawn since the last call
        are rebuilt."""
        if not self.cfg.enabled:
            return {}
        n = self.n
        if self._fields is None:
            self._fields = {name: np.repeat(self._base[name][None], n, axis=0)
                            for name in _FIELDS}  # fmt: skip
            self._dirty[:] = True
        ids = np.flatnonzero(self._dirty)
        if len(ids):
            self._write_rows(self._fields, ids)
            self._dirty[:] = False
        return self._fields

    def _write_rows(self, out: dict[str, np.ndarray], ids: np.ndarray) -> None:
        a, b, nom = self.act, self.bodies, self.nominal
        for name in _FIELDS:
            out[name][ids] = self._base[name]
        out["geom_friction"][ids, :, 0] = self.friction[ids, None]
        out["body_mass"][ids, b[0]] = nom["mass"] + self.mass_delta[ids]
        # the COM divides by the subtree masses: the mass body and each of its ancestors
        out["body_subtreemass"][np.ix_(ids, self._mass_chain)] += self.mass_delta[ids, None]
        out["body_ipos"][ids[:, None], b[None, :]] = nom["ipos"] + self.com[ids]
        out["actuator_gainprm"][ids[:, None], a[None, :], 0] = self.kp[ids]
        out["actuator_biasprm"][ids[:, None], a[None, :], 1] = -self.kp[ids]
        out["actuator_biasprm"][ids[:, None], a[None, :], 2] = -self.kd[ids]
        out["actuator_forcerange"][ids[:, None], a[None, :]] = (
            nom["force"] * self.strength[ids][:, :, None]
        )

    def effort_limit(self) -> np.ndarray:
        """(N, k) effort limit of each robot's lower joints [N m]."""
        return np.abs(self.nominal["force"][:, 1]) * self.strength

    def privileged(self) -> np.ndarray:
        """(N, 3) friction, base mass offset / 5 kg, mean motor strength - 1 (for the critic
        and the teacher)."""
        return np.stack([self.friction, self.mass_delta / 5.0,
                         self.strength.mean(axis=1) - 1.0], axis=1)  # fmt: skip

    def noise(self, rng: np.random.Generator, n: int) -> np.ndarray | None:
        """(n, 36) uniform noise for ang_vel 3, gravity 3, q 15, dq 15; None when off."""
        c = self.cfg
        if not (c.enabled and c.noise):
            return None
        scale = np.concatenate([np.full(3, c.noise_ang_vel), np.full(3, c.noise_gravity),
                                np.full(15, c.noise_q), np.full(15, c.noise_dq)])  # fmt: skip
        return rng.uniform(-1.0, 1.0, size=(n, 36)) * scale

    def push_steps(self, rng: np.random.Generator, n: int, dt: float) -> np.ndarray:
        """(n,) control steps until the next push."""
        lo, hi = self.cfg.push_interval_s
        return np.round(rng.uniform(lo, hi, size=n) / dt).astype(np.int64)
