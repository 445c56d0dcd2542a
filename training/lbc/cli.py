"""`htd train lbc --stage teacher|student --iterations N --envs E --out DIR`

    htd train lbc --stage teacher --iterations 500 --envs 24 --out runs/t
    htd train lbc --stage teacher --iterations 500 --out runs/t --resume runs/t
    htd train lbc --stage student --teacher runs/t --iterations 50 --out runs/s
    # at scale: all robots as MuJoCo Warp worlds on a GPU, PPO on the same GPU
    htd train lbc --stage teacher --physics warp --device cuda:0 \
        --envs 4096 --iterations 3000 --out runs/t_gpu

`--set section.key=value` overrides any config field (sections: env, rewards,
randomization, curriculum, arms, ppo, dagger; e.g. `--set rewards.sigma_h=0.05`,
`--set randomization.enabled=false`); an unknown key is an error naming the valid ones.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
from typing import Any

from common.config import ConfigError

_ENV_SECTIONS = ("rewards", "randomization", "curriculum", "arms")


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _override(obj: Any, key: str, value: Any, where: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(obj)}
    if key not in names:
        raise ConfigError(f"--set {where}.{key}: unknown key; valid: {', '.join(names)}")
    current = getattr(obj, key)
    if isinstance(current, tuple) and isinstance(value, list | tuple):
        value = tuple(value)
    elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif current is not None and not isinstance(value, type(current)) and key != "weights":
        raise ConfigError(f"--set {where}.{key}={value!r}: expected {type(current).__name__}")
    if key == "weights" or isinstance(current, dict):
        value = {**current, **value}
    return dataclasses.replace(obj, **{key: value})


def build_config(a: argparse.Namespace) -> Any:
    """The RunConfig of the options; a mistake raises ConfigError (a ValueError)."""
    from .dagger import DaggerConfig
    from .env import EnvConfig
    from .ppo import PPOConfig
    from .train import RunConfig

    if a.physics == "mujoco" and a.device != "cpu" and a.stage == "student":
        raise ConfigError(f"--device {a.device}: the student stage runs its networks on the CPU; "
                         "a GPU is used there only with --physics warp")  # fmt: skip
    env = EnvConfig(num_envs=a.envs, seed=a.seed, hands=a.hands, physics=a.physics,
                    device=a.device if a.physics == "warp" else "cpu")  # fmt: skip
    ppo, dagger = PPOConfig(), DaggerConfig()
    for item in a.set or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        path, text = item.split("=", 1)
        section, key = path.split(".", 1)
        value = _parse_value(text)
        if section == "env":
            env = _override(env, key, value, "env")
        elif section in _ENV_SECTIONS:
            sub = _override(getattr(env, section), key, value, section)
            env = dataclasses.replace(env, **{section: sub})
        elif section == "ppo":
            ppo = _override(ppo, key, value, "ppo")
        elif section == "dagger":
            dagger = _override(dagger, key, value, "dagger")
        else:
            valid = ", ".join(("env", *_ENV_SECTIONS, "ppo", "dagger"))
            raise ConfigError(f"--set {item!r}: unknown section {section!r}; valid: {valid}")
    if a.restart_lr and (a.stage != "teacher" or not a.resume):
        raise ConfigError(f"--restart-lr {a.restart_lr}: only with --stage teacher --resume DIR")
    return RunConfig(out=a.out, iterations=a.iterations, resume=a.resume or "",
                     teacher=a.teacher or "", minutes=a.minutes, save_every=a.save_every,
                     threads=a.threads, env=env, ppo=ppo, dagger=dagger,
                     restart_lr=a.restart_lr,
                     device=a.device if a.stage == "teacher" else "cpu")  # fmt: skip


def add_args(t: argparse.ArgumentParser) -> None:
    """The `htd train lbc` options."""
    t.add_argument("--stage", choices=("teacher", "student"), required=True)
    t.add_argument("--iterations", type=int, default=100)
    t.add_argument("--envs", type=int, default=16)
    t.add_argument("--out", required=True)
    t.add_argument("--resume", default="", help="run folder of the same stage to continue")
    t.add_argument("--teacher", default="", help="teacher run folder (student stage)")
    t.add_argument("--minutes", type=float, default=0.0, help="wall-clock cap (0 = none)")
    t.add_argument("--save-every", type=int, default=25)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--hands", choices=("rigid", "sim"), default="rigid")
    t.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    t.add_argument("--physics", choices=("mujoco", "warp"), default="mujoco",
                   help="mujoco: one MjData per robot on this CPU; warp: MuJoCo Warp worlds "
                   "on --device (docs/lbc_training.md)")  # fmt: skip
    t.add_argument("--device", default="cpu",
                   help="cpu or cuda:N: the warp physics' device and the teacher's torch "
                   "device")  # fmt: skip
    t.add_argument(
        "--restart-lr",
        type=float,
        default=0.0,
        help="teacher --resume: restart the adaptive learning rate at this value "
        "(the schedule can settle at its 1e-5 floor); 0 keeps the saved one",
    )
    t.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")


def main(a: argparse.Namespace) -> int:
    """`htd train lbc`: train the teacher (PPO) or the student (DAgger)."""
    from . import train

    try:
        cfg = build_config(a)
    except ValueError as e:  # a config class's own check, e.g. EnvConfig's
        raise ConfigError(str(e)) from e
    (train.train_teacher if a.stage == "teacher" else train.train_student)(cfg)
    return 0
