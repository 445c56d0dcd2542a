"""Vectorised-in-process LBC training environment: N G1 robots, one MjData each (physics.py),
200 Hz physics, 50 Hz control (4 physics steps per action), numpy batches.

    env = LBCEnv(EnvConfig(num_envs=16))
    obs = env.reset()                       # dict of (N, .) float32 arrays
    obs, reward, done, info = env.step(a)   # a: (N, 15) raw policy outputs

Action: target = default pose + 0.25 * a (legs then waist, BODY_JOINTS[LOWER] order), tracked
by the model's PD position actuators with effort limits. The arms follow `arm_motion`.

Observation groups (all float32):
- "policy" (N, 60): DESIGN §4b: ang_vel 3 (pelvis frame), projected gravity 3, command 7,
  q - default 15, dq 15, last action 15, foot contact bits 2 (left, right); with noise.
- "critic" (N, 60): the same without noise.
- "privileged" (N, 11): pelvis linear velocity (pelvis frame) 3, pelvis height, torso
  height, torso roll/pitch/yaw (heading frame) 3, friction, base mass offset / 5 kg, motor
  strength - 1.
- "student" (N, 160): student.py's layout (the policy group's first 58 without the
  contact bits, then the proprio (51) of steps t-1 and t-2), built exactly as the rl
  backend's `ObsBuilder` builds it at deployment (tests compare the two).

Episodes end on the fallen rule (DESIGN §4b: pelvis z < 0.18 m or gravity z > -0.25), on
unstable physics (terminated), or after `episode_s` (time-out). Ended robots are reset
inside `step`; the returned observation is then the new episode's first.

Physics (`EnvConfig.physics`, physics.py): "mujoco" steps one MjData per robot on
`EnvConfig.physics_threads` CPU threads (chunks of robots, one model copy each; the results
do not depend on the thread count); "warp" steps all robots as the worlds of one MuJoCo Warp
`Data` on `EnvConfig.device` (a GPU at scale; Warp's "cpu" device in the tests). The engine
is the only part that touches the physics state; everything here is array code on (N, ...)
batches shared by both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

import mujoco
import numpy as np

from common import robot, spatial
from common.g1.rates import CONTROL_DT, PHYSICS_PER_CONTROL

from . import rewards
from .arm_motion import ArmConfig, ArmMotion, load_arm_clips
from .curriculum import CommandCurriculum, CurriculumConfig
from .physics import PHYSICS, BatchPhysics, Layout, make_physics, resolve_threads
from .randomization import RandomizationConfig, Randomizer

ACTION_SCALE: Final = 0.25
TEACHER_OBS: Final = 60
PRIVILEGED_OBS: Final = 11
STUDENT_OBS: Final = 160
FEET: Final = ("left_ankle_roll_link", "right_ankle_roll_link")
KNEES: Final = ("left_knee_link", "right_knee_link")


@dataclass(frozen=True)
class EnvConfig:
    """num_envs robots; hands: "rigid" = common.g1.lbc_model's model (fingers welded,
    nv 35, ~2x faster) or "sim" = the sim service's model (actuated fingers held open).

    episode_s / resample_s: episode length and command hold time [s]; contact_thr: foot
    contact bit threshold on the foot's normal force [N]; soft_limit: share of each lower
    joint's range inside which the joint-limit penalty is zero; init_noise_q: uniform noise on
    the initial joint angles [rad]; self_contacts_undesired: whether robot-robot contacts
    (e.g. an arm brushing the torso under the arm disturbance) count for the undesired-contact
    penalty (False: only contacts of non-foot bodies with the environment count);
    physics: "mujoco" or "warp" (physics.py); device: where "warp" runs ("cuda:0", "cpu";
    "mujoco" runs on "cpu" only); physics_threads: the threads "mujoco" steps the robots on
    (0 = every core this process may run on, `os.sched_getaffinity`; at most one per robot;
    the results are the same for any value; set it when several training processes share
    a machine; "warp" ignores it).
    """

    num_envs: int = 16
    seed: int = 0
    hands: str = "rigid"
    episode_s: float = 20.0
    resample_s: tuple[float, float] = (4.0, 8.0)
    action_clip: float = 10.0
    contact_thr: float = 1.0
    soft_limit: float = 0.95
    init_noise_q: float = 0.05
    max_qvel: float = 200.0
    self_contacts_undesired: bool = False
    physics: str = "mujoco"
    device: str = "cpu"
    physics_threads: int = 0
    rewards: rewards.RewardConfig = field(default_factory=rewards.RewardConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    arms: ArmConfig = field(default_factory=ArmConfig)

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise ValueError(f"EnvConfig.num_envs must be >= 1, got {self.num_envs}")
        if self.hands not in ("rigid", "sim"):
            raise ValueError(f"EnvConfig.hands {self.hands!r}; valid: 'rigid', 'sim'")
        if self.physics not in PHYSICS:
            raise ValueError(f"EnvConfig.physics {self.physics!r}; valid: {', '.join(PHYSICS)}")
        if self.physics == "mujoco" and self.device != "cpu":
            raise ValueError(f"EnvConfig.device {self.device!r}: physics 'mujoco' runs on "
                             "'cpu' only (use physics 'warp' for a GPU)")  # fmt: skip
        resolve_threads(self.physics_threads, self.num_envs)  # raises naming the key
        if self.episode_s <= 0 or not 0 < self.resample_s[0] <= self.resample_s[1]:
            raise ValueError("EnvConfig: episode_s > 0 and 0 < resample_s[0] <= [1]")


def build_training_model(hands: str) -> mujoco.MjModel:
    """The G1 the robots share (the sim's masses, gains, effort and joint limits)."""
    if hands == "rigid":
        from common.g1.lbc_model import build_lbc_model

        return build_lbc_model(margin=(0.0,) * robot.N_LOWER).model
    from common.g1.model import G1ModelConfig, build_model

    return build_model(G1ModelConfig(fixed_base=False, tactile=False), None)[0]


class LBCEnv:
    """N robots stepped in lockstep; see the module docstring."""

    def __init__(self, cfg: EnvConfig, model: mujoco.MjModel | None = None) -> None:
        self.cfg = cfg
        self.n = n = cfg.num_envs
        self.rng = np.random.default_rng(cfg.seed)
        self.model = m = model if model is not None else build_training_model(cfg.hands)
        self._scratch = mujoco.MjData(m)  # initial poses (kinematics only)
        self._index(m)
        self.physics: BatchPhysics = make_physics(cfg.physics, m, n, self.layout, cfg.max_qvel,
                                             cfg.device, cfg.physics_threads)  # fmt: skip
        self.randomizer = Randomizer(cfg.randomization, m, n, self.lower_act,
                                     np.array([self.pelvis, self.torso]))  # fmt: skip
        clips = load_arm_clips(cfg.arms.mcap) if cfg.arms.mcap else []
        self.arms = ArmMotion(cfg.arms, n, m.actuator_ctrlrange[self.upper_act], self.rng,
                              CONTROL_DT, clips)  # fmt: skip
        self.curriculum = CommandCurriculum(cfg.curriculum)
        self.max_episode_length = int(round(cfg.episode_s / CONTROL_DT))
        self._alloc()
        self.reset()

    # -- setup ---------------------------------------------------------------------------

    def _index(self, m: mujoco.MjModel) -> None:
        ids = [m.joint(j).id for j in robot.BODY_JOINTS]
        self.body_qpos = m.jnt_qposadr[ids].copy()
        self.body_dof = m.jnt_dofadr[ids].copy()
        self.layout = lay = Layout(m, FEET, KNEES)
        self.lower_act, self.upper_act = lay.lower_act, lay.upper_act
        self.finger_act = np.array([a for a in range(m.nu) if "_hand_" in m.actuator(a).name],
                                   np.int64)  # fmt: skip
        self.lower_qpos = self.body_qpos[robot.LOWER]
        self.lower_dof = self.body_dof[robot.LOWER]
        self.pelvis, self.torso, self.feet, self.knees = lay.pelvis, lay.torso, lay.feet, lay.knees
        self.nonfoot = lay.nonfoot
        sphere = mujoco.mjtGeom.mjGEOM_SPHERE
        self.foot_geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in self.feet
                                    and m.geom_type[g] == sphere])  # fmt: skip
        self.default = np.array(robot.DEFAULT_POSE[robot.LOWER])
        self.default_body = np.array(robot.DEFAULT_POSE)
        self.ctrl_range = m.actuator_ctrlrange[self.lower_act].copy()
        lo, hi = m.jnt_range[ids][robot.LOWER].T
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * self.cfg.soft_limit
        self.q_soft = (mid - half, mid + half)
        self.tau_nominal = np.abs(m.actuator_forcerange[self.lower_act, 1]).copy()

    def _alloc(self) -> None:
        n = self.n
        self.cmd = np.zeros((n, 7))
        self.cmd_timer = np.zeros(n, np.int64)
        self.push_timer = np.zeros(n, np.int64)
        self.ep_len = np.zeros(n, np.int64)
        self.ep_return = np.zeros(n)
        self.action = np.zeros((n, robot.N_LOWER))
        self.last_action = np.zeros((n, robot.N_LOWER))
        self.prev_dq = np.zeros((n, robot.N_LOWER))
        self.prev_foot = np.zeros((n, 2, 3))
        self.t_contact = np.zeros((n, 2))
        self.t_air = np.zeros((n, 2))
        self.hist1 = np.zeros((n, 51))
        self.hist2 = np.zeros((n, 51))
        self.now = np.zeros((n, 51))
        self.finished: list[tuple[float, int, bool]] = []  # (return, length, timed out)
        self._height_sum, self._height_n = 0.0, 0

    # -- episodes ------------------------------------------------------------------------

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every robot; returns the first observation."""
        self._reset_ids(np.arange(self.n))
        ids = np.arange(self.n)
        return self._observe(self._state(ids=ids), fresh=ids)

    def _reset_ids(self, ids: np.ndarray) -> None:
        m, rng, d = self.model, self.rng, self._scratch
        self.randomizer.draw(rng, ids)
        self.physics.set_params(self.randomizer.world_fields())
        self.arms.reset(ids)
        qpos, ctrl = np.zeros((len(ids), m.nq)), np.zeros((len(ids), m.nu))
        for k in range(len(ids)):
            mujoco.mj_resetData(m, d)
            q = self.default_body.copy()
            q[robot.LOWER] += rng.uniform(-1, 1, robot.N_LOWER) * self.cfg.init_noise_q
            d.qpos[self.body_qpos] = q
            yaw = rng.uniform(-np.pi, np.pi)
            d.qpos[3:7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            mujoco.mj_kinematics(m, d)
            g = self.foot_geoms
            d.qpos[2] -= np.min(d.geom_xpos[g, 2] - m.geom_size[g, 0]) - 0.002
            qpos[k] = d.qpos
            ctrl[k, self.lower_act] = q[robot.LOWER]
            ctrl[k, self.upper_act] = q[robot.UPPER]
            if len(self.finger_act):
                ctrl[k, self.finger_act] = m.actuator_ctrlrange[self.finger_act, 0]
        self.physics.reset(ids, qpos, ctrl)
        self.cmd[ids] = self.curriculum.sample(rng, len(ids))
        self.cmd_timer[ids] = self._hold_steps(len(ids))
        self.push_timer[ids] = self.randomizer.push_steps(rng, len(ids), CONTROL_DT)
        for buf in (self.ep_len, self.ep_return, self.t_contact, self.t_air):
            buf[ids] = 0
        self.action[ids] = 0.0
        self.last_action[ids] = 0.0

    def _hold_steps(self, k: int) -> np.ndarray:
        lo, hi = self.cfg.resample_s
        return np.round(self.rng.uniform(lo, hi, size=k) / CONTROL_DT).astype(np.int64)

    # -- stepping ------------------------------------------------------------------------

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray,
                                                 dict[str, Any]]:  # fmt: skip
        """Apply (N, 15) raw actions for one 20 ms control step."""
        a = np.clip(np.asarray(actions, np.float64), -self.cfg.action_clip, self.cfg.action_clip)
        a = np.where(np.isfinite(a), a, 0.0)
        self.last_action, self.action = self.action, a
        self.hist2, self.hist1 = self.hist1, self.now
        target = np.clip(self.default + ACTION_SCALE * a, *self.ctrl_range.T)
        arms = self.arms.step()
        push = self.push_timer <= 0
        self._physics(target, arms, push)
        self.push_timer[push] = self.randomizer.push_steps(self.rng, int(push.sum()), CONTROL_DT)
        self.push_timer -= 1
        self.ep_len += 1
        s = self._state(target)
        fallen = (s["base_pos"][:, 2] < robot.FALLEN_HEIGHT) | (
            s["gravity_b"][:, 2] > robot.FALLEN_GRAVITY_Z
        )
        terminated = fallen | ~self.healthy
        s["terminated"] = terminated
        reward, parts = rewards.compute(s, self.cfg.rewards)
        self._height_sum += float(np.sum(rewards.height(s, self.cfg.rewards)))
        self._height_n += self.n
        self.ep_return += reward
        time_out = (self.ep_len >= self.max_episode_length) & ~terminated
        done = terminated | time_out
        self._commands()
        ids = np.flatnonzero(done)
        for i in ids:
            self.finished.append((float(self.ep_return[i]), int(self.ep_len[i]), bool(time_out[i])))
        if len(ids):
            self._reset_ids(ids)
            s = self._state(target, ids=ids)
        s["cmd"] = self.cmd.copy()  # the next action is taken under the new commands
        obs = self._observe(s, fresh=ids)
        info = {"time_outs": time_out, "terms": parts, "fallen": fallen}
        return obs, reward.astype(np.float32), done, info

    def _physics(self, target: np.ndarray, arms: np.ndarray, push: np.ndarray) -> None:
        """One control step of the physics engine: targets, arms, pushes, PHYSICS_PER_CONTROL
        physics steps."""
        m, cfg = self.model, self.cfg
        kick = self.rng.uniform(-1, 1, size=(self.n, 2)) * cfg.randomization.push_vel
        pushes = cfg.randomization.enabled and cfg.randomization.push_vel > 0
        ctrl = np.zeros((self.n, m.nu))
        ctrl[:, self.lower_act] = target
        ctrl[:, self.upper_act] = arms
        if len(self.finger_act):
            ctrl[:, self.finger_act] = m.actuator_ctrlrange[self.finger_act, 0]
        kicks = np.where(push[:, None], kick, 0.0) if pushes and push.any() else None
        self.physics.step(ctrl, kicks, PHYSICS_PER_CONTROL)

    # the engine's gathered arrays (physics.py)
    qpos = property(lambda self: self.physics.qpos)
    qvel = property(lambda self: self.physics.qvel)
    healthy = property(lambda self: self.physics.healthy)

    def _commands(self) -> None:
        self.cmd_timer -= 1
        ids = np.flatnonzero(self.cmd_timer <= 0)
        if len(ids):
            self.cmd[ids] = self.curriculum.sample(self.rng, len(ids))
            self.cmd_timer[ids] = self._hold_steps(len(ids))

    # -- state, observations -------------------------------------------------------------

    def _state(self, target: np.ndarray | None = None,
               ids: np.ndarray | None = None) -> dict[str, np.ndarray]:  # fmt: skip
        """The reward state dict (rewards.py) from the gathered arrays."""
        ph = self.physics
        q = ph.qpos[:, self.lower_qpos]
        dq = ph.qvel[:, self.lower_dof]
        foot = ph.xpos[:, 2:4]
        f_foot = ph.cfrc[:, self.feet, 3:6]
        contact = f_foot[:, :, 2] > self.cfg.contact_thr
        if ids is not None:  # robots just reset: no history of their own yet
            self.prev_dq[ids] = dq[ids]
            self.prev_foot[ids] = foot[ids]
            self.t_contact[ids] = 0.0
            self.t_air[ids] = 0.0
        else:
            self.t_contact = np.where(contact, self.t_contact + CONTROL_DT, 0.0)
            self.t_air = np.where(contact, 0.0, self.t_air + CONTROL_DT)
        if target is None:
            target = q
        r = self.randomizer
        s: dict[str, np.ndarray] = {
            "cmd": self.cmd.copy(),
            "base_pos": ph.qpos[:, 0:3].copy(),
            "base_quat": ph.qpos[:, 3:7].copy(),
            "base_lin_vel_w": ph.qvel[:, 0:3].copy(),
            "base_ang_vel_b": ph.qvel[:, 3:6].copy(),
            "gravity_b": -spatial.quat_to_mat(ph.qpos[:, 3:7])[:, 2, :],
            "torso_quat": ph.xquat[:, 1].copy(),
            "torso_height": ph.xpos[:, 1, 2].copy(),
            "q": q,
            "dq": dq,
            "ddq": (dq - self.prev_dq) / CONTROL_DT,
            "tau": ph.act_force.copy(),
            "tau_comp": r.kp * (target - q) - r.kd * dq,
            "tau_max": np.broadcast_to(self.tau_nominal, q.shape),
            "action": self.action,
            "last_action": self.last_action,
            "q_default": self.default,
            "q_soft_min": self.q_soft[0],
            "q_soft_max": self.q_soft[1],
            "contact": contact,
            "foot_force": f_foot,
            "foot_vel": (foot - self.prev_foot) / CONTROL_DT,
            "t_contact": self.t_contact.copy(),
            "t_air": self.t_air.copy(),
            "foot_pos": foot.copy(),
            "knee_pos": ph.xpos[:, 4:6].copy(),
            "com": ph.com.copy(),
            "nonfoot_force": (
                np.linalg.norm(ph.cfrc[:, self.nonfoot, 3:6], axis=2)
                if self.cfg.self_contacts_undesired
                else ph.env_contact.copy()
            ),
            "terminated": np.zeros(self.n, bool),
        }
        self.prev_dq = dq.copy()
        self.prev_foot = foot.copy()
        return s

    def _observe(self, s: dict[str, np.ndarray], fresh: np.ndarray) -> dict[str, np.ndarray]:
        n = self.n
        clean = np.concatenate([s["base_ang_vel_b"], s["gravity_b"], s["q"] - self.default,
                                s["dq"]], axis=1)  # fmt: skip
        noise = self.randomizer.noise(self.rng, n)
        noisy = clean + noise if noise is not None else clean
        self.now = np.concatenate([noisy, self.action], axis=1)
        if len(fresh):  # ObsBuilder.reset: the history is the first frame, no action yet
            self.now[fresh, 36:] = 0.0
            self.hist1[fresh] = self.now[fresh]
            self.hist2[fresh] = self.now[fresh]
        now = self.now
        cmd, contact = s["cmd"], s["contact"].astype(np.float64)
        policy = np.concatenate([now[:, :6], cmd, now[:, 6:], contact], axis=1)
        critic = np.concatenate([clean[:, :6], cmd, clean[:, 6:], now[:, 36:], contact], axis=1)
        rot = spatial.quat_to_mat(s["base_quat"])
        lin_b = np.einsum("nji,nj->ni", rot, s["base_lin_vel_w"])
        rpy = spatial.torso_rpy(s["base_quat"], s["torso_quat"])
        priv = np.concatenate([lin_b, s["base_pos"][:, 2:3], s["torso_height"][:, None], rpy,
                               self.randomizer.privileged()], axis=1)  # fmt: skip
        student = np.concatenate([now[:, :6], cmd, now[:, 6:], self.hist1, self.hist2], axis=1)
        return {
            "policy": policy.astype(np.float32),
            "critic": critic.astype(np.float32),
            "privileged": priv.astype(np.float32),
            "student": student.astype(np.float32),
        }

    # -- bookkeeping ---------------------------------------------------------------------

    def pop_finished(self) -> list[tuple[float, int, bool]]:
        """Episodes finished since the last call: (return, length, timed out)."""
        out, self.finished = self.finished, []
        return out

    def curriculum_step(self, survival: float) -> bool:
        """Advance the height curriculum from the height tracking since the last call."""
        tracking = self._height_sum / max(1, self._height_n)
        self._height_sum, self._height_n = 0.0, 0
        return self.curriculum.update(tracking, survival)
