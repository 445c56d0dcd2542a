"""Student distillation by DAgger (paper: "the student rolls out its own actions in simulation
while being supervised by the teacher's reference actions at each timestep, L2 loss").

Each iteration: roll the env for `steps_per_iter` control steps; at every step and robot the
executed action is the teacher's with probability beta_i = beta_decay ** i (i = iteration;
so iteration 0 is teacher-driven and later ones are the student's own) and the student's
otherwise; every visited state is labelled with the teacher's deterministic action and
aggregated into a bounded buffer; then `epochs` passes of minibatch regression
||a_S - a_T||^2 on the buffer. The student is student.py's `make_policy` MLP; its
`obs_mean`/`obs_std` buffers are set from the first iteration's data and kept.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from .env import LBCEnv
from .ppo import to_tensordict
from .student import ACTION_DIM, OBS_DIM, make_policy


@dataclass(frozen=True)
class DaggerConfig:
    hidden: tuple[int, ...] = (256, 128, 64)
    steps_per_iter: int = 48
    epochs: int = 4
    batch_size: int = 2048
    learning_rate: float = 1e-3
    buffer_size: int = 200_000
    beta_decay: float = 0.5
    std_floor: float = 1e-2

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Buffer:
    """Aggregated (student obs, teacher action) pairs; the oldest dropped beyond `size`."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.obs = np.zeros((0, OBS_DIM), np.float32)
        self.act = np.zeros((0, ACTION_DIM), np.float32)

    def add(self, obs: np.ndarray, act: np.ndarray) -> None:
        self.obs = np.concatenate([self.obs, obs])[-self.size :]
        self.act = np.concatenate([self.act, act])[-self.size :]

    def __len__(self) -> int:
        return len(self.obs)


class Dagger:
    """One student, one frozen teacher actor, one env; `iteration()` runs one DAgger step."""

    def __init__(self, env: LBCEnv, teacher: torch.nn.Module, cfg: DaggerConfig,
                 student: torch.nn.Module | None = None) -> None:  # fmt: skip
        self.env, self.teacher, self.cfg = env, teacher.eval(), cfg
        self.student = student if student is not None else make_policy(list(cfg.hidden))
        self.opt = torch.optim.Adam(self.student.parameters(), lr=cfg.learning_rate)
        self.buffer = Buffer(cfg.buffer_size)
        self.it = 0
        self.normalized = student is not None
        self.obs = env.reset()

    def teacher_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        with torch.inference_mode():
            a = self.teacher(to_tensordict({k: obs[k] for k in ("policy", "privileged",
                                                                "critic")}))  # fmt: skip
        return a.numpy().astype(np.float32)

    def student_action(self, obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.student(torch.from_numpy(obs)).numpy().astype(np.float32)

    def rollout(self) -> dict[str, Any]:
        """Collect one iteration's labelled states; returns rollout statistics."""
        env, beta = self.env, self.cfg.beta_decay**self.it
        obs_s, act_t, rew = [], [], []
        terms: dict[str, float] = {}
        for _ in range(self.cfg.steps_per_iter):
            a_t = self.teacher_action(self.obs)
            obs_s.append(self.obs["student"])
            act_t.append(a_t)
            if beta >= 1.0:
                a = a_t
            else:
                a_s = self.student_action(self.obs["student"])
                use_t = env.rng.random(env.n) < beta
                a = np.where(use_t[:, None], a_t, a_s)
            self.obs, r, _, info = env.step(a)
            rew.append(r)
            for k, v in info["terms"].items():
                terms[k] = terms.get(k, 0.0) + float(v.mean()) / self.cfg.steps_per_iter
        self.buffer.add(np.concatenate(obs_s), np.concatenate(act_t))
        return {"reward": float(np.mean(rew)), "beta": beta, "terms": terms}

    def fit(self) -> float:
        """`epochs` passes over the buffer; returns the mean loss of the last pass."""
        c, s = self.cfg, self.student
        if not self.normalized:
            s.get_buffer("obs_mean").copy_(torch.from_numpy(self.buffer.obs.mean(axis=0)))
            s.get_buffer("obs_std").copy_(
                torch.from_numpy(np.maximum(self.buffer.obs.std(axis=0), c.std_floor))
            )
            self.normalized = True
        obs, act = torch.from_numpy(self.buffer.obs), torch.from_numpy(self.buffer.act)
        losses: list[float] = []
        for _ in range(c.epochs):
            losses = []
            for idx in torch.randperm(len(obs)).split(c.batch_size):
                loss = torch.mean(torch.sum((s(obs[idx]) - act[idx]) ** 2, dim=1))
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()
                losses.append(loss.item())
        return float(np.mean(losses))

    def iteration(self) -> dict[str, Any]:
        stats = self.rollout()
        stats["loss"] = self.fit()
        stats["buffer"] = len(self.buffer)
        self.it += 1
        return stats
