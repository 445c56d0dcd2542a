"""The LBC student: its network, its observation/action contract and its checkpoint format.

Checkpoint = one directory, `model.safetensors` (weights, and the optional buffers
`obs_mean`, `obs_std`) + `config.json`:

    {"format": "htd-lbc/1",
     "policy": {"hidden": [512, 256, 128], "activation": "elu"},
     "spec": {...the observation/action contract, `expected_spec()`...},
     "extra": {...provenance, free JSON...}}

and, when training could export it, `policy.onnx` (`infer.export_onnx`). The spec must equal
`expected_spec()` on every key the runtime relies on (obs layout and size, action size and
scale, joint order, default pose, rates, command order); anything else is refused with a
`CheckpointError` listing each mismatch. torch is imported only inside the functions here.

Observation (student, 160 = 58 + 2 x 51), float32, blocks in this order:

    ang_vel 3 (pelvis frame) | gravity 3 | command 7 (vx vy wz h roll pitch yaw) |
    q - default 15 | dq 15 | last action 15 |          <- the 58 of DESIGN §4b (no contact bits)
    history t-1: ang_vel 3, gravity 3, q - default 15, dq 15, action 15 (51) |
    history t-2: the same 51

each block multiplied by its `obs_scale` from the spec. Action (15): a, target =
default + action_scale * a, in BODY_JOINTS[LOWER] order. The rl backend
(services/lbc/rl.py) builds this observation from the measured state; the training env
(env.py) builds the same for N robots at once.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from common import robot
from common.commands import FIELDS, NEUTRAL

if TYPE_CHECKING:
    import torch

FORMAT: Final = "htd-lbc/1"
WEIGHTS_FILE: Final = "model.safetensors"
CONFIG_FILE: Final = "config.json"
ONNX_FILE: Final = "policy.onnx"
PROPRIO_BLOCKS: Final = (("ang_vel", 3), ("gravity", 3), ("q", 15), ("dq", 15), ("action", 15))
OBS_BLOCKS: Final = (
    ("ang_vel", 3), ("gravity", 3), ("command", 7), ("q", 15), ("dq", 15), ("action", 15),
    *((f"hist1_{n}", k) for n, k in PROPRIO_BLOCKS),
    *((f"hist2_{n}", k) for n, k in PROPRIO_BLOCKS),
)  # fmt: skip
OBS_DIM: Final = sum(k for _, k in OBS_BLOCKS)  # 160
ACTION_DIM: Final = robot.N_LOWER
ACTION_SCALE: Final = 0.25


class CheckpointError(ValueError):
    """A checkpoint the rl backend refuses; the message says why."""


def expected_spec() -> dict[str, Any]:
    """The observation/action contract this runtime implements (see the module docstring)."""
    return {
        "obs_layout": [[n, k] for n, k in OBS_BLOCKS],
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "action_scale": ACTION_SCALE,
        "joint_order": list(robot.BODY_JOINTS[robot.LOWER]),
        "default_pose": [round(x, 6) for x in robot.DEFAULT_POSE[robot.LOWER]],
        "command_order": list(FIELDS),
        "neutral_command": list(NEUTRAL),
        "control_hz": 50,
        "physics_hz": 200,
    }


def check_spec(spec: dict[str, Any]) -> list[str]:
    """Every way `spec` differs from `expected_spec()` (empty when it matches)."""
    want = expected_spec()
    out = []
    for key, value in want.items():
        if key not in spec:
            out.append(f"spec.{key} missing (expected {value!r})")
        elif key == "default_pose":
            got = np.asarray(spec[key], np.float64)
            if got.shape != (15,) or not np.allclose(got, value, atol=1e-6):
                out.append(f"spec.default_pose {spec[key]!r} != {value!r}")
        elif spec[key] != value and not (isinstance(value, float) and np.isclose(spec[key], value)):
            out.append(f"spec.{key} {spec[key]!r} != {value!r}")
    scales = spec.get("obs_scale", {})
    if not isinstance(scales, dict) or not set(scales) <= {n for n, _ in PROPRIO_BLOCKS} | {
        "command"
    }:
        out.append(f"spec.obs_scale {scales!r}: keys must be among ang_vel, gravity, command, "
                   "q, dq, action")  # fmt: skip
    return out


def _mlp(obs_dim: int, act_dim: int, hidden: list[int], activation: str) -> torch.nn.Module:
    import torch

    acts = {"elu": torch.nn.ELU, "relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}
    if activation not in acts:
        raise CheckpointError(f"policy.activation {activation!r}; valid: {', '.join(acts)}")

    class StudentMLP(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            dims = [obs_dim, *hidden]
            layers: list[torch.nn.Module] = []
            for a, b in zip(dims[:-1], dims[1:], strict=True):
                layers += [torch.nn.Linear(a, b), acts[activation]()]
            layers.append(torch.nn.Linear(dims[-1], act_dim))
            self.net = torch.nn.Sequential(*layers)
            self.register_buffer("obs_mean", torch.zeros(obs_dim))
            self.register_buffer("obs_std", torch.ones(obs_dim))

        obs_mean: torch.Tensor
        obs_std: torch.Tensor

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = self.net((obs - self.obs_mean) / self.obs_std)
            return out  # (B, 160) -> (B, 15)

    return StudentMLP()


def make_policy(hidden: list[int], activation: str = "elu") -> torch.nn.Module:
    """An untrained student of the expected shape (training and tests start from it)."""
    return _mlp(OBS_DIM, ACTION_DIM, hidden, activation)


def save_student(
    directory: str | os.PathLike[str],
    policy: torch.nn.Module,
    hidden: list[int],
    activation: str = "elu",
    spec: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a student checkpoint (weights + config.json); `spec` defaults to the expected."""
    from safetensors.torch import save_file

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": FORMAT,
        "policy": {"hidden": hidden, "activation": activation},
        "spec": spec if spec is not None else expected_spec(),
        "extra": extra or {},
    }
    state = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    save_file(state, str(d / (WEIGHTS_FILE + ".tmp")))
    os.replace(d / (WEIGHTS_FILE + ".tmp"), d / WEIGHTS_FILE)
    (d / (CONFIG_FILE + ".tmp")).write_text(json.dumps(meta, indent=2))
    os.replace(d / (CONFIG_FILE + ".tmp"), d / CONFIG_FILE)
    return d


def load_student(directory: str | os.PathLike[str]) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Load and validate a student checkpoint; raises CheckpointError naming every problem.
    Returns the policy (eval mode) and the spec."""
    policy, meta = load_student_with_config(directory)
    return policy, meta["spec"]


def load_student_with_config(
    directory: str | os.PathLike[str],
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """`load_student`, returning the whole config.json (as parsed) instead of its spec."""
    d = Path(directory)
    if not (d / CONFIG_FILE).is_file() or not (d / WEIGHTS_FILE).is_file():
        raise CheckpointError(f"{d}: not an LBC checkpoint (needs {CONFIG_FILE} and "
                              f"{WEIGHTS_FILE})")  # fmt: skip
    try:
        meta = json.loads((d / CONFIG_FILE).read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{d / CONFIG_FILE}: not JSON ({e})") from e
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{d}: format {meta.get('format')!r}, expected {FORMAT!r}")
    problems = check_spec(meta.get("spec") or {})
    if problems:
        raise CheckpointError(f"{d}: observation/action spec mismatch: " + "; ".join(problems))
    pol = meta.get("policy") or {}
    policy = _mlp(OBS_DIM, ACTION_DIM, list(pol.get("hidden", [])), pol.get("activation", "elu"))
    from safetensors.torch import load_file

    try:
        policy.load_state_dict(load_file(str(d / WEIGHTS_FILE)), strict=True)
    except (RuntimeError, OSError) as e:
        raise CheckpointError(f"{d}: weights do not fit policy {pol}: {e}") from e
    return policy.eval(), meta


def weights_digest(state: Mapping[str, torch.Tensor]) -> str:
    """sha256 (hex) of a state dict: for each tensor in sorted key order, its key, dtype and
    shape (one JSON line), then its raw bytes (C order, on the CPU). The same weights give
    the same digest whichever module or file they come from; any changed element, dtype,
    shape or name changes it."""
    import torch

    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(json.dumps([key, str(t.dtype), list(t.shape)]).encode() + b"\n")
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def model_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The part of a config.json (as parsed) that `model_digest` covers: everything but the
    free provenance `extra` (format, policy: layers and activation, spec: observation
    layout and scales, action size and scale, joint order, default pose, rates...)."""
    return {k: v for k, v in config.items() if k != "extra"}


def model_digest(state: Mapping[str, torch.Tensor], config: Mapping[str, Any]) -> str:
    """sha256 (hex) of a checkpoint: `weights_digest(state)`, then `model_config(config)` as
    canonical JSON (sorted keys, no spaces, ASCII). The same weights and config give the
    same digest whatever the file's key order, indentation or `extra`; any changed weight or
    config value (an activation, a scale, a layer) changes it."""
    canon = json.dumps(model_config(config), sort_keys=True, separators=(",", ":"))
    h = hashlib.sha256(b"htd-lbc model digest 1\n")
    h.update(weights_digest(state).encode() + b"\n")
    h.update(canon.encode())
    return h.hexdigest()
