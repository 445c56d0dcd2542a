"""The two training stages and their checkpoints.

Teacher run folder (`train_teacher`):
    teacher.safetensors   actor.* and critic.* weights (rsl-rl MLPModel state dicts)
    optimizer.pt          Adam state (torch.save of tensors only; loaded weights_only=True)
    teacher.json          format htd-lbc-teacher/1: iteration, samples, wall time, learning
                          rate, curriculum level, the env and PPO configs
    log.jsonl             one JSON object per iteration

Student run folder (`train_student`): a student.py checkpoint (model.safetensors +
config.json via `save_student`, loadable by the `rl` backend) plus dagger_optimizer.pt,
dagger.json, log.jsonl, record.json (the training record) and policy.onnx when onnx is
installed. Both stages resume from their folder (`resume=`) and stop after `iterations`
more iterations or `minutes` of wall time, whichever comes first.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .dagger import Dagger, DaggerConfig
from .env import EnvConfig, LBCEnv
from .infer import export_onnx
from .student import load_student, save_student

log = logging.getLogger(__name__)
TEACHER_FORMAT = "htd-lbc-teacher/1"


@dataclass(frozen=True)
class RunConfig:
    """One training run. resume: a run folder of the same stage to continue from; teacher:
    the teacher run folder the student distils; minutes: wall-clock cap (0 = none); device:
    where the teacher's networks and PPO updates run (torch: "cpu", "cuda:0"; the student's
    small MLPs stay on the CPU). The physics engine and its device are `env.physics` and
    `env.device`."""

    out: str
    iterations: int = 100
    resume: str = ""
    teacher: str = ""
    minutes: float = 0.0
    save_every: int = 25
    threads: int = 1
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: Any = None  # PPOConfig (imported lazily with rsl-rl)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    restart_lr: float = 0.0  # teacher resume: restart the adaptive learning rate here (0: keep)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.iterations < 0 or self.save_every < 1 or self.threads < 1:
            raise ValueError("RunConfig: iterations >= 0, save_every >= 1, threads >= 1")
        if self.restart_lr < 0:
            raise ValueError("RunConfig: restart_lr >= 0")


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _append_log(path: Path, rec: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec, default=_jsonable) + "\n")


class EpisodeStats:
    """Running means of the last 100 finished episodes."""

    def __init__(self) -> None:
        self.ret: deque[float] = deque(maxlen=100)
        self.len: deque[int] = deque(maxlen=100)
        self.timeouts: deque[bool] = deque(maxlen=100)

    def add(self, finished: list[tuple[float, int, bool]]) -> None:
        for r, n, t in finished:
            self.ret.append(r)
            self.len.append(n)
            self.timeouts.append(t)

    def summary(self) -> dict[str, float]:
        if not self.len:
            return {"episode_return": float("nan"), "episode_length": float("nan"),
                    "timeout_share": float("nan")}  # fmt: skip
        return {"episode_return": float(np.mean(self.ret)),
                "episode_length": float(np.mean(self.len)),
                "timeout_share": float(np.mean(self.timeouts))}  # fmt: skip


def _out_of_time(t0: float, minutes: float) -> bool:
    return minutes > 0 and time.perf_counter() - t0 > 60 * minutes


# -- teacher ----------------------------------------------------------------------------------


def save_teacher(d: Path, alg: Any, meta: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    d.mkdir(parents=True, exist_ok=True)
    state = {f"actor.{k}": v for k, v in alg.actor.state_dict().items()}
    state |= {f"critic.{k}": v for k, v in alg.critic.state_dict().items()}
    state = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    save_file(state, str(d / "teacher.safetensors.tmp"))
    os.replace(d / "teacher.safetensors.tmp", d / "teacher.safetensors")
    torch.save(alg.optimizer.state_dict(), d / "optimizer.pt.tmp")
    os.replace(d / "optimizer.pt.tmp", d / "optimizer.pt")
    _write_json(d / "teacher.json", {"format": TEACHER_FORMAT, **meta})


def load_teacher_meta(d: str | Path) -> dict[str, Any]:
    p = Path(d) / "teacher.json"
    if not p.is_file():
        raise FileNotFoundError(f"{d}: not a teacher run folder (no teacher.json)")
    meta = json.loads(p.read_text())
    if meta.get("format") != TEACHER_FORMAT:
        raise ValueError(f"{p}: format {meta.get('format')!r}, expected {TEACHER_FORMAT!r}")
    return dict(meta)


def _teacher_weights(d: str | Path, prefix: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    w = load_file(str(Path(d) / "teacher.safetensors"))
    return {k[len(prefix) + 1 :]: v for k, v in w.items() if k.startswith(prefix + ".")}


def ppo_config_of(meta: dict[str, Any]) -> Any:
    from .ppo import PPOConfig

    p = dict(meta["ppo"])
    for k in ("actor_hidden", "critic_hidden"):
        p[k] = tuple(p[k])
    return PPOConfig(**p)


def train_teacher(cfg: RunConfig) -> dict[str, Any]:
    """PPO on the privileged observations; returns the training record."""
    from .ppo import PPOConfig, RslVecEnv, make_ppo

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    prior: dict[str, Any] = {"iteration": 0, "samples": 0, "wall_s": 0.0}
    ppo_cfg = cfg.ppo or PPOConfig()
    if cfg.resume:
        prior = load_teacher_meta(cfg.resume)
        ppo_cfg = ppo_config_of(prior)
    env = LBCEnv(replace(cfg.env, seed=cfg.env.seed + int(prior["iteration"])))
    venv = RslVecEnv(env, cfg.device)
    alg = make_ppo(venv, ppo_cfg, cfg.device)
    if cfg.resume:
        alg.actor.load_state_dict(_teacher_weights(cfg.resume, "actor"))
        alg.critic.load_state_dict(_teacher_weights(cfg.resume, "critic"))
        # on the CPU: load_state_dict moves the moments to the parameters' device and keeps
        # Adam's step counters on the host (no device sync per parameter and update)
        opt = torch.load(Path(cfg.resume) / "optimizer.pt", weights_only=True,
                         map_location="cpu")  # fmt: skip
        alg.optimizer.load_state_dict(opt)
        alg.learning_rate = cfg.restart_lr or float(prior["learning_rate"])
        for g in alg.optimizer.param_groups:
            g["lr"] = alg.learning_rate
        env.curriculum.load_state(prior["curriculum"])
    it0, samples, wall0 = int(prior["iteration"]), int(prior["samples"]), float(prior["wall_s"])
    stats, t0 = EpisodeStats(), time.perf_counter()
    obs = venv.get_observations()
    alg.train_mode()
    meta: dict[str, Any] = {}
    it = it0
    for it in range(it0, it0 + cfg.iterations):
        t_it = time.perf_counter()
        rew, terms = 0.0, dict.fromkeys(env.cfg.rewards.weights, 0.0)
        with torch.inference_mode():
            for _ in range(ppo_cfg.steps_per_env):
                actions = alg.act(obs)
                obs, r, d, extras = venv.step(actions)
                alg.process_env_step(obs, r, d, extras)
                rew += float(r.mean()) / ppo_cfg.steps_per_env
                for k, v in venv.last_terms.items():
                    terms[k] += float(v.mean()) / ppo_cfg.steps_per_env
            alg.compute_returns(obs)
        t_collect = time.perf_counter() - t_it
        losses = alg.update()
        samples += env.n * ppo_cfg.steps_per_env
        stats.add(env.pop_finished())
        ep = stats.summary()
        moved = env.curriculum_step(survival=ep["episode_length"] / env.max_episode_length
                                    if stats.len else 0.0)  # fmt: skip
        if moved:
            stats = EpisodeStats()
        rec = {"it": it + 1, "reward": rew, **ep, "samples": samples,
               "collect_s": round(t_collect, 3), "iter_s": round(time.perf_counter() - t_it, 3),
               "lr": alg.learning_rate, "action_std": alg.actor.output_std.mean().item(),
               "height_low": env.curriculum.height_low,
               "range_scale": env.curriculum.scale, "losses": losses, "terms": terms}  # fmt: skip
        _append_log(out / "log.jsonl", rec)
        log.info("it %d reward %.4f ep_len %.1f ep_ret %.2f value %.4f surr %.4f std %.3f "
                 "h_low %.2f %.2fs", it + 1, rew, ep["episode_length"], ep["episode_return"],
                 losses.get("value", float("nan")), losses.get("surrogate", float("nan")),
                 rec["action_std"], env.curriculum.height_low, rec["iter_s"])  # fmt: skip
        meta = {"iteration": it + 1, "samples": samples,
                "wall_s": wall0 + time.perf_counter() - t0, "learning_rate": alg.learning_rate,
                "curriculum": env.curriculum.state(), "last": {k: rec[k] for k in (
                    "reward", "episode_return", "episode_length", "timeout_share")},
                "env": asdict(env.cfg), "ppo": ppo_cfg.as_dict()}  # fmt: skip
        done = it + 1 == it0 + cfg.iterations or _out_of_time(t0, cfg.minutes)
        if (it + 1) % cfg.save_every == 0 or done:
            save_teacher(out, alg, meta)
        if done:
            break
    if not meta:  # zero iterations: still leave a loadable folder
        meta = {"iteration": it0, "samples": samples, "wall_s": wall0,
                "learning_rate": alg.learning_rate, "curriculum": env.curriculum.state(),
                "env": asdict(env.cfg), "ppo": ppo_cfg.as_dict()}  # fmt: skip
        save_teacher(out, alg, meta)
    return meta


# -- student ----------------------------------------------------------------------------------


def load_teacher_actor(d: str | Path, obs: dict[str, np.ndarray]) -> torch.nn.Module:
    """The teacher's actor (deterministic output) from a teacher run folder."""
    from .ppo import make_teacher_actor, to_tensordict

    meta = load_teacher_meta(d)
    actor = make_teacher_actor(to_tensordict(obs), ppo_config_of(meta))
    actor.load_state_dict(_teacher_weights(d, "actor"))
    return actor.eval()


def save_student_run(d: Path, dag: Dagger, meta: dict[str, Any], onnx: bool = False) -> None:
    hidden = list(dag.cfg.hidden)
    save_student(d, dag.student, hidden, "elu", extra={"training": meta})
    torch.save(dag.opt.state_dict(), d / "dagger_optimizer.pt.tmp")
    os.replace(d / "dagger_optimizer.pt.tmp", d / "dagger_optimizer.pt")
    _write_json(d / "dagger.json", meta)
    _write_json(d / "record.json", meta)
    if onnx:
        export_onnx(dag.student, d / "policy.onnx")


def train_student(cfg: RunConfig) -> dict[str, Any]:
    """DAgger from a teacher run folder; returns the training record."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    if not cfg.teacher:
        raise ValueError("the student stage needs a teacher run folder (--teacher DIR)")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    tmeta = load_teacher_meta(cfg.teacher)
    prior: dict[str, Any] = {"iteration": 0, "samples": 0, "wall_s": 0.0}
    student = None
    if cfg.resume:
        prior = json.loads((Path(cfg.resume) / "dagger.json").read_text())
        student, _ = load_student(cfg.resume)
        student.train()
    env = LBCEnv(replace(cfg.env, seed=cfg.env.seed + 1000 + int(prior["iteration"])))
    env.curriculum.load_state(tmeta["curriculum"])
    teacher = load_teacher_actor(cfg.teacher, env.reset())
    dag = Dagger(env, teacher, cfg.dagger, student)
    dag.it = int(prior["iteration"])
    if cfg.resume:
        dag.opt.load_state_dict(torch.load(Path(cfg.resume) / "dagger_optimizer.pt",
                                           weights_only=True))  # fmt: skip
    samples, wall0, t0 = int(prior["samples"]), float(prior["wall_s"]), time.perf_counter()
    stats, meta = EpisodeStats(), dict(prior)
    for k in range(cfg.iterations):
        t_it = time.perf_counter()
        s = dag.iteration()
        samples += env.n * cfg.dagger.steps_per_iter
        stats.add(env.pop_finished())
        rec = {"it": dag.it, **s, **stats.summary(), "samples": samples,
               "iter_s": round(time.perf_counter() - t_it, 3)}  # fmt: skip
        _append_log(out / "log.jsonl", rec)
        log.info("it %d loss %.4f reward %.4f beta %.3f ep_len %.1f buffer %d %.2fs", dag.it,
                 s["loss"], s["reward"], s["beta"], rec["episode_length"], s["buffer"],
                 rec["iter_s"])  # fmt: skip
        meta = {"stage": "student", "iteration": dag.it, "samples": samples,
                "wall_s": wall0 + time.perf_counter() - t0, "teacher": str(cfg.teacher),
                "teacher_iteration": tmeta["iteration"], "teacher_samples": tmeta["samples"],
                "teacher_wall_s": tmeta["wall_s"], "teacher_last": tmeta.get("last", {}),
                "last": {k2: rec[k2] for k2 in ("loss", "reward", "episode_return",
                                                 "episode_length", "timeout_share")},
                "dagger": cfg.dagger.as_dict(), "env": asdict(env.cfg)}  # fmt: skip
        done = k + 1 == cfg.iterations or _out_of_time(t0, cfg.minutes)
        if dag.it % cfg.save_every == 0 or done:
            save_student_run(out, dag, meta, onnx=done)
        if done:
            break
    if cfg.iterations == 0:
        save_student_run(out, dag, meta, onnx=True)
    return meta
