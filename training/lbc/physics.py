"""The two physics engines of the LBC training env: one environment definition, two steppers.

- `MujocoPhysics` ("mujoco"): one `MjData` per robot, stepped on T threads
  (`EnvConfig.physics_threads`), each over a fixed contiguous chunk of the robots and its
  own copy of the `MjModel` (taken at construction); each robot's randomized parameters are
  written into its chunk's model copy right before it steps. MuJoCo's bindings release the
  GIL inside `mj_step`, so the chunks step in parallel; every robot sees the same model
  values and runs the same code as in one serial loop, so the results do not depend on T
  (bitwise; tests compare T = 1 and 2). The CPU path, and the tests'.
- `WarpPhysics` ("warp"): MuJoCo Warp (`mujoco_warp`), all robots as the worlds of one
  batched `Data`, each randomized field a per-world model array, one batched `step` per
  physics step. On a CUDA device this is the scale-out path (thousands of robots on one GPU);
  on Warp's "cpu" device it runs the same kernels slowly, which is how the tests check it
  here (no GPU in CI). Kernels are compiled on first use (about a minute on this CPU, then
  cached by Warp under ~/.cache/warp).

Both take the same inputs and fill the same (N, ...) numpy arrays, so everything above them
(commands, rewards, observations, resets, curriculum) is shared code in `env.py`:

    qpos (N, nq), qvel (N, nv), act_force (N, 15) lower actuator forces, xpos (N, T, 3) of the
    tracked bodies, xquat (N, 2, 4) pelvis and torso, com (N, 3) robot COM, cfrc (N, nbody, 6)
    external (contact) wrench per body, env_contact (N, B) per non-foot robot body the largest
    contact force against the environment [N], healthy (N,) bool.

The gathered body quantities are those `mj_step` leaves: positions of the step's start
state (MuJoCo computes them before integrating) and `cfrc_ext` from `rnePostConstraint`.
"""

from __future__ import annotations

import concurrent.futures
import copy
import os
from typing import Any, Final, Protocol

import mujoco
import numpy as np

from common import robot

PHYSICS: Final = ("mujoco", "warp")
_BAD = np.array([mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                 mujoco.mjtWarning.mjWARN_BADQVEL], int)  # fmt: skip


class Layout:
    """Indices the physics and the env share (bodies tracked, actuators, contact bodies)."""

    def __init__(self, m: mujoco.MjModel, feet: tuple[str, ...], knees: tuple[str, ...]) -> None:
        act = np.array([m.actuator(j).id for j in robot.BODY_JOINTS])
        self.lower_act, self.upper_act = act[robot.LOWER], act[robot.UPPER]
        self.pelvis, self.torso = m.body("pelvis").id, m.body("torso_link").id
        self.feet = np.array([m.body(b).id for b in feet])
        self.knees = np.array([m.body(b).id for b in knees])
        self.track = np.array([self.pelvis, self.torso, *self.feet, *self.knees])
        root = m.body_rootid[self.pelvis]
        bodies = [b for b in range(1, m.nbody) if m.body_rootid[b] == root]
        self.nonfoot = np.array([b for b in bodies if b not in set(self.feet.tolist())])
        self.nonfoot_slot = np.full(m.nbody, -1)
        self.nonfoot_slot[self.nonfoot] = np.arange(len(self.nonfoot))
        self.is_robot = np.zeros(m.nbody, bool)
        self.is_robot[bodies] = True


def env_contact_force(layout: Layout, model: mujoco.MjModel, world: np.ndarray,
                      geom: np.ndarray, force: np.ndarray, n: int) -> np.ndarray:  # fmt: skip
    """(n, B) largest contact force [N] of each non-foot robot body against the environment,
    from a flat list of contacts: world (C,), geom (C, 2), force (C,) normal+friction norm."""
    out = np.zeros((n, len(layout.nonfoot)))
    if len(world) == 0:
        return out
    b1, b2 = model.geom_bodyid[geom[:, 0]], model.geom_bodyid[geom[:, 1]]
    r1, r2 = layout.is_robot[b1], layout.is_robot[b2]
    env = r1 != r2
    slot = layout.nonfoot_slot[np.where(r1, b1, b2)]
    keep = env & (slot >= 0)
    np.maximum.at(out, (world[keep], slot[keep]), force[keep])
    return out


class BatchPhysics(Protocol):
    """What `LBCEnv` needs of a physics engine (see the module docstring for the arrays)."""

    n: int
    qpos: np.ndarray
    qvel: np.ndarray
    act_force: np.ndarray
    xpos: np.ndarray
    xquat: np.ndarray
    com: np.ndarray
    cfrc: np.ndarray
    env_contact: np.ndarray
    healthy: np.ndarray

    def set_params(self, params: dict[str, np.ndarray]) -> None:
        """Per-robot model fields (`Randomizer.world_fields`); {} keeps the nominal model."""

    def reset(self, ids: np.ndarray, qpos: np.ndarray, ctrl: np.ndarray) -> None:
        """Robots `ids` restart at rest at qpos (k, nq) with actuator targets ctrl (k, nu)."""

    def step(self, ctrl: np.ndarray, kick: np.ndarray | None, substeps: int) -> None:
        """Hold ctrl (N, nu) for `substeps` physics steps; kick (N, 2) is added to the base
        xy velocity first (None: no push)."""


class _Arrays:
    def _alloc(self, m: mujoco.MjModel, n: int, layout: Layout) -> None:
        self.n, self.model, self.layout = n, m, layout
        self.qpos = np.zeros((n, m.nq))
        self.qvel = np.zeros((n, m.nv))
        self.act_force = np.zeros((n, robot.N_LOWER))
        self.xpos = np.zeros((n, len(layout.track), 3))
        self.xquat = np.zeros((n, 2, 4))
        self.com = np.zeros((n, 3))
        self.cfrc = np.zeros((n, m.nbody, 6))
        self.env_contact = np.zeros((n, len(layout.nonfoot)))
        self.healthy = np.ones(n, bool)


def resolve_threads(threads: int, n: int) -> int:
    """Threads `MujocoPhysics` uses for `threads` (0 = every CPU this process may run on)
    and n robots: at most one per robot."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"EnvConfig.physics_threads must be an int >= 0 (0 = all cores), "
                         f"got {threads!r}")  # fmt: skip
    if threads == 0:
        threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)  # fmt: skip
    return max(1, min(threads, n))


class MujocoPhysics(_Arrays):
    """One MjData per robot, stepped on `threads` threads (see the module docstring).

    Chunk k (robots `chunks[k]`, contiguous) owns `models[k]`, a copy of the model taken
    here: the shared model `model` is never written (it stays nominal, as on Warp); edit
    the model before building the env, not `env.model` after. The calling thread steps
    chunk 0, a persistent pool the others; a chunk is stepped by one thread at a time and
    writes only its own robots' rows of the gathered arrays."""

    name = "mujoco"

    def __init__(self, m: mujoco.MjModel, n: int, layout: Layout, max_qvel: float,
                 threads: int = 1) -> None:  # fmt: skip
        self._alloc(m, n, layout)
        self.max_qvel = max_qvel
        self.datas = [mujoco.MjData(m) for _ in range(n)]
        self.params: dict[str, np.ndarray] = {}
        self.threads = t = resolve_threads(threads, n)
        bounds = [k * n // t for k in range(t + 1)]
        self.chunks = [range(bounds[k], bounds[k + 1]) for k in range(t)]
        self.owner = np.repeat(np.arange(t), np.diff(bounds))  # robot -> chunk
        self.models = [copy.copy(m) for _ in range(t)]
        self._f6 = [np.zeros(6) for _ in range(t)]
        body = m.geom_bodyid  # per geom: a robot body?, its non-foot slot (-1: none)
        self._geom_robot = layout.is_robot[body]
        self._geom_slot = np.where(self._geom_robot, layout.nonfoot_slot[body], -1)
        self._pool = (concurrent.futures.ThreadPoolExecutor(t - 1, "mujoco-physics")
                      if t > 1 else None)  # fmt: skip

    def set_params(self, params: dict[str, np.ndarray]) -> None:
        self.params = params

    def _apply(self, i: int) -> mujoco.MjModel:
        """Robot i's randomized fields into its chunk's model copy, which is returned."""
        m = self.models[self.owner[i]]
        for name, value in self.params.items():
            getattr(m, name)[:] = value[i]
        return m

    def reset(self, ids: np.ndarray, qpos: np.ndarray, ctrl: np.ndarray) -> None:
        for k, i in enumerate(ids):
            d = self.datas[i]
            m = self._apply(i)
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[k]
            d.ctrl[:] = ctrl[k]
            mujoco.mj_forward(m, d)
            self._gather(i, d, m, self._f6[self.owner[i]])
        self.healthy[ids] = True

    def step(self, ctrl: np.ndarray, kick: np.ndarray | None, substeps: int) -> None:
        if self._pool is None:
            self._step_chunk(0, ctrl, kick, substeps)
            return
        futures = [self._pool.submit(self._step_chunk, k, ctrl, kick, substeps)
                   for k in range(1, self.threads)]  # fmt: skip
        try:
            self._step_chunk(0, ctrl, kick, substeps)
        finally:  # every chunk has stopped before this returns or raises
            concurrent.futures.wait(futures)
        for f in futures:
            f.result()  # re-raises a chunk's exception

    def _step_chunk(self, k: int, ctrl: np.ndarray, kick: np.ndarray | None,
                    substeps: int) -> None:  # fmt: skip
        f6 = self._f6[k]
        for i in self.chunks[k]:
            if not self.healthy[i]:
                continue
            d = self.datas[i]
            m = self._apply(i)
            d.ctrl[:] = ctrl[i]
            if kick is not None:
                d.qvel[0:2] += kick[i]
            mujoco.mj_step(m, d, substeps)  # the GIL is released inside
            mujoco.mj_rnePostConstraint(m, d)
            bad = d.warning.number[_BAD].any()
            # the max is NaN if any qvel is, and a NaN or inf max fails the comparison
            self.healthy[i] = not bad and bool(np.abs(d.qvel).max() < self.max_qvel)
            if self.healthy[i]:
                self._gather(i, d, m, f6)

    def _gather(self, i: int, d: mujoco.MjData, m: mujoco.MjModel, f6: np.ndarray) -> None:
        lay = self.layout
        self.qpos[i] = d.qpos
        self.qvel[i] = d.qvel
        self.act_force[i] = d.actuator_force[lay.lower_act]
        self.xpos[i] = d.xpos[lay.track]
        self.xquat[i, 0] = d.xquat[lay.pelvis]
        self.xquat[i, 1] = d.xquat[lay.torso]
        self.com[i] = d.subtree_com[lay.pelvis]
        self.cfrc[i] = d.cfrc_ext
        self.env_contact[i] = 0.0
        if d.ncon:  # `env_contact_force`, computing the forces of the counted contacts only
            geom = d.contact.geom
            robot, slot = self._geom_robot[geom], self._geom_slot[geom]
            slot = np.where(robot[:, 0], slot[:, 0], slot[:, 1])
            keep = np.flatnonzero((robot[:, 0] != robot[:, 1]) & (slot >= 0))
            if len(keep):
                force = np.empty(len(keep))
                for k, c in enumerate(keep):
                    mujoco.mj_contactForce(m, d, c, f6)
                    force[k] = np.linalg.norm(f6[:3])
                np.maximum.at(self.env_contact[i], slot[keep], force)


#: Model fields the randomizer writes (all per-world "*" fields in MuJoCo Warp).
WORLD_FIELDS: Final = ("geom_friction", "body_mass", "body_subtreemass", "body_ipos",
                       "actuator_gainprm", "actuator_biasprm", "actuator_forcerange")  # fmt: skip


class WarpPhysics(_Arrays):
    """All robots as the worlds of one MuJoCo Warp `Data` (see the module docstring).

    device: a Warp device ("cuda:0", "cpu"); nconmax / njmax: contacts and constraint rows
    allocated per world. MuJoCo Warp drops what does not fit and flags it in `Data.overflow`:
    a world that ran out of constraint rows is marked unhealthy (so it terminates and is
    reset, like a robot whose physics went bad in the MuJoCo loop), and an overflow of the
    shared contact pools is an error naming the setting to raise.
    """

    name = "warp"

    def __init__(self, m: mujoco.MjModel, n: int, layout: Layout, max_qvel: float,
                 device: str = "cuda:0", nconmax: int = 96, njmax: int = 512) -> None:  # fmt: skip
        try:
            import mujoco_warp as mjw
            import warp as wp
        except ImportError as e:  # pragma: no cover - both are dependencies
            raise RuntimeError("physics 'warp' needs the mujoco-warp package") from e
        self._alloc(m, n, layout)
        self.mjw, self.wp, self.max_qvel = mjw, wp, max_qvel
        wp.config.log_level = wp.LOG_WARNING  # no banner, no line per compiled module
        wp.init()
        try:
            self.device = wp.get_device(device)
        except (RuntimeError, ValueError) as e:
            valid = ", ".join(str(d) for d in wp.get_devices())
            msg = f"env.device {device!r}: not a Warp device here; valid: {valid}"
            raise ValueError(msg) from e
        d0 = mujoco.MjData(m)
        mujoco.mj_forward(m, d0)
        with wp.ScopedDevice(self.device):
            self.m: Any = mjw.put_model(m)
            self.m.opt.warn_overflow = 0  # checked here per control step, no device printf
            self.d: Any = mjw.put_data(m, d0, nworld=n, nconmax=nconmax, njmax=njmax)
            self._force: Any = wp.zeros(self.d.naconmax, dtype=wp.spatial_vector)
            self._ids: Any = wp.array(np.arange(self.d.naconmax, dtype=np.int32), dtype=int)
            self._mask: Any = wp.zeros(n, dtype=bool)
        ot = mjw._src.types.OverflowType
        self._per_world = int(ot.NEFC | ot.NJMAX_NNZ)
        self._shared = int(ot.BROADPHASE | ot.NARROWPHASE | ot.CCD)
        self.overflow_worlds = 0  # worlds marked unhealthy for lack of constraint rows
        self._fields: dict[str, Any] = {}

    def set_params(self, params: dict[str, np.ndarray]) -> None:
        wp = self.wp
        with wp.ScopedDevice(self.device):
            for name, value in params.items():
                if name not in WORLD_FIELDS:
                    raise KeyError(f"per-world field {name!r}; valid: {', '.join(WORLD_FIELDS)}")
                arr = self._fields.get(name)
                data = np.ascontiguousarray(value, np.float32)
                if arr is None:
                    arr = wp.array(data, dtype=getattr(self.m, name).dtype)
                    self._fields[name] = arr
                    setattr(self.m, name, arr)
                else:
                    arr.assign(data)

    def reset(self, ids: np.ndarray, qpos: np.ndarray, ctrl: np.ndarray) -> None:
        wp, mjw, d = self.wp, self.mjw, self.d
        mask = np.zeros(self.n, bool)
        mask[ids] = True
        with wp.ScopedDevice(self.device):
            self._mask.assign(mask)
            mjw.reset_data(self.m, d, reset=self._mask)
            q, u = d.qpos.numpy(), d.ctrl.numpy()
            q[ids], u[ids] = qpos, ctrl
            d.qpos.assign(q)
            d.ctrl.assign(u)
            mjw.forward(self.m, d)
            mjw.rne_postconstraint(self.m, d)
        self.healthy[ids] = True
        self._gather(ids)

    def step(self, ctrl: np.ndarray, kick: np.ndarray | None, substeps: int) -> None:
        wp, mjw, d = self.wp, self.mjw, self.d
        with wp.ScopedDevice(self.device):
            d.ctrl.assign(np.ascontiguousarray(ctrl, np.float32))
            if kick is not None:
                v = d.qvel.numpy()
                v[:, 0:2] += kick
                d.qvel.assign(v)
            for _ in range(substeps):
                mjw.step(self.m, d)
            mjw.rne_postconstraint(self.m, d)
        flags = d.overflow.numpy()  # sticky per world until its reset
        if np.any(flags & self._shared):
            bits = int(np.bitwise_or.reduce(flags & self._shared))
            raise RuntimeError(f"mujoco_warp contact pool overflow (flags {bits}, "
                               f"{d.naconmax} contacts for {self.n} worlds); raise "
                               "WarpPhysics nconmax")  # fmt: skip
        short = (flags & self._per_world) != 0
        self.overflow_worlds += int(np.sum(short & self.healthy))
        self.healthy &= ~short
        qvel = d.qvel.numpy()
        self.healthy &= (
            np.all(np.isfinite(qvel), axis=1)
            & np.all(np.isfinite(d.qacc.numpy()), axis=1)
            & (np.max(np.abs(qvel), axis=1) < self.max_qvel)
        )
        self._gather(np.flatnonzero(self.healthy))

    def _gather(self, ids: np.ndarray) -> None:
        """Copy the robots `ids` out (one device-to-host copy per array for all robots)."""
        wp, mjw, d, lay = self.wp, self.mjw, self.d, self.layout
        self.qpos[ids] = d.qpos.numpy()[ids]
        self.qvel[ids] = d.qvel.numpy()[ids]
        self.act_force[ids] = d.actuator_force.numpy()[ids][:, lay.lower_act]
        xpos, xquat = d.xpos.numpy(), d.xquat.numpy()
        self.xpos[ids] = xpos[ids][:, lay.track]
        self.xquat[ids, 0] = xquat[ids, lay.pelvis]
        self.xquat[ids, 1] = xquat[ids, lay.torso]
        self.com[ids] = d.subtree_com.numpy()[ids, lay.pelvis]
        self.cfrc[ids] = d.cfrc_ext.numpy()[ids]
        nc = min(int(d.nacon.numpy()[0]), d.naconmax)
        self.env_contact[ids] = 0.0
        if nc:  # copy only the nc live contacts to the host
            with wp.ScopedDevice(self.device):
                mjw.contact_force(self.m, d, self._ids[:nc], False, self._force[:nc])
            world = d.contact.worldid[:nc].numpy()
            geom = d.contact.geom[:nc].numpy()
            f = np.linalg.norm(self._force[:nc].numpy()[:, 0:3], axis=1)  # force:torque
            got = env_contact_force(lay, self.model, world, geom, f, self.n)
            self.env_contact[ids] = got[ids]


def make_physics(name: str, m: mujoco.MjModel, n: int, layout: Layout, max_qvel: float,
                 device: str, threads: int = 1) -> BatchPhysics:  # fmt: skip
    """threads: `MujocoPhysics`' threads (0 = all cores); "warp" ignores it."""
    if name == "mujoco":
        if device != "cpu":
            raise ValueError(f"env.device {device!r}: physics 'mujoco' runs on 'cpu' only")
        return MujocoPhysics(m, n, layout, max_qvel, threads)
    if name == "warp":
        return WarpPhysics(m, n, layout, max_qvel, device)
    raise ValueError(f"env.physics {name!r}; valid: {', '.join(PHYSICS)}")
