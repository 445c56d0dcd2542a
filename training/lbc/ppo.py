"""The teacher's PPO: rsl-rl-lib's `PPO` and `MLPModel` on our numpy env.

`RslVecEnv` adapts `LBCEnv` to rsl-rl's `VecEnv` (TensorDict observations, torch rewards and
dones, `time_outs` for bootstrapping). `make_ppo` builds the algorithm from a `PPOConfig`.
The rollout/update loop itself is in train.py (ours, so that logging, checkpoints and resume
follow this project's conventions rather than the runner's pickled `model_N.pt`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from rsl_rl.algorithms import PPO
from rsl_rl.env import VecEnv
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from .env import LBCEnv

#: Which observation groups each network reads (env.py documents the groups).
OBS_GROUPS: dict[str, list[str]] = {
    "actor": ["policy", "privileged"],
    "critic": ["critic", "privileged"],
}


@dataclass(frozen=True)
class PPOConfig:
    """rsl-rl PPO settings (its names); defaults as in legged_gym/Isaac Lab locomotion."""

    steps_per_env: int = 24
    actor_hidden: tuple[int, ...] = (256, 128, 128)
    critic_hidden: tuple[int, ...] = (256, 128, 128)
    init_std: float = 1.0
    learning_rate: float = 1e-3
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    value_loss_coef: float = 1.0
    entropy_coef: float = 0.005
    desired_kl: float = 0.01
    max_grad_norm: float = 1.0
    obs_groups: dict[str, list[str]] = field(default_factory=lambda: dict(OBS_GROUPS))

    def rsl_cfg(self) -> dict[str, Any]:
        """The runner-style config dict `PPO.construct_algorithm` reads."""
        return {
            "num_steps_per_env": self.steps_per_env,
            "obs_groups": {k: list(v) for k, v in self.obs_groups.items()},
            "multi_gpu": None,
            "algorithm": {
                "class_name": "rsl_rl.algorithms:PPO",
                "learning_rate": self.learning_rate,
                "num_learning_epochs": self.num_learning_epochs,
                "num_mini_batches": self.num_mini_batches,
                "clip_param": self.clip_param,
                "gamma": self.gamma,
                "lam": self.lam,
                "value_loss_coef": self.value_loss_coef,
                "entropy_coef": self.entropy_coef,
                "desired_kl": self.desired_kl,
                "max_grad_norm": self.max_grad_norm,
                "schedule": "adaptive",
                "use_clipped_value_loss": True,
            },
            "actor": {**_mlp_cfg(self.actor_hidden), "distribution_cfg": {
                "class_name": "rsl_rl.modules:GaussianDistribution",
                "init_std": self.init_std, "std_type": "scalar"}},
            "critic": _mlp_cfg(self.critic_hidden),
        }  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _mlp_cfg(hidden: tuple[int, ...]) -> dict[str, Any]:
    return {"class_name": "rsl_rl.models:MLPModel", "hidden_dims": list(hidden),
            "activation": "elu", "obs_normalization": True}  # fmt: skip


def to_tensordict(obs: dict[str, np.ndarray], device: str = "cpu") -> TensorDict:
    n = len(next(iter(obs.values())))
    return TensorDict({k: torch.from_numpy(v).to(device) for k, v in obs.items()},
                      batch_size=[n], device=device)  # fmt: skip


class RslVecEnv(VecEnv):
    """rsl-rl's VecEnv over an `LBCEnv` (numpy in, torch out)."""

    def __init__(self, env: LBCEnv, device: str = "cpu") -> None:
        self.env = env
        self.num_envs = env.n
        self.num_actions = 15
        self.max_episode_length = env.max_episode_length
        self.device = device
        self.cfg: dict[str, Any] = {}
        self.episode_length_buf = torch.zeros(env.n, dtype=torch.long, device=device)
        self._obs = to_tensordict(env.reset(), device)
        self.last_terms: dict[str, np.ndarray] = {}

    def get_observations(self) -> TensorDict:
        return self._obs

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        obs, reward, done, info = self.env.step(actions.detach().cpu().numpy())
        self._obs = to_tensordict(obs, self.device)
        self.episode_length_buf = torch.from_numpy(self.env.ep_len.copy()).to(self.device)
        self.last_terms = info["terms"]
        extras = {"time_outs": torch.from_numpy(info["time_outs"]).to(self.device)}
        return (self._obs, torch.from_numpy(reward).to(self.device),
                torch.from_numpy(done).to(self.device), extras)  # fmt: skip


def make_ppo(venv: RslVecEnv, cfg: PPOConfig, device: str = "cpu") -> PPO:
    return PPO.construct_algorithm(venv.get_observations(), venv, cfg.rsl_cfg(), device)


def make_teacher_actor(obs: TensorDict, cfg: PPOConfig) -> MLPModel:
    """A teacher actor of `cfg`'s shape (load its state dict for distillation)."""
    rc = cfg.rsl_cfg()
    actor_cfg = {k: v for k, v in rc["actor"].items() if k != "class_name"}
    groups = {k: list(v) for k, v in cfg.obs_groups.items()}
    return MLPModel(obs, groups, "actor", 15, **actor_cfg)
