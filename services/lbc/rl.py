"""The `rl` backend: a deployable student policy (MLP) read from a checkpoint directory.

Checkpoint = one directory, `model.safetensors` (weights, and the optional buffers
`obs_mean`, `obs_std`) + `config.json`:

    {"format": "htd-lbc/1",
     "policy": {"hidden": [512, 256, 128], "activation": "elu"},
     "spec": {...the observation/action contract, `expected_spec()`...},
     "extra": {...provenance, free JSON...}}

The spec must equal `expected_spec()` on every key the runtime relies on (obs layout and
size, action size and scale, joint order, default pose, rates, command order); anything else
is refused with a `CheckpointError` listing each mismatch. torch is imported only here.

Observation (student, 160 = 58 + 2 x 51), float32, blocks in this order:

    ang_vel 3 (pelvis frame) | gravity 3 | command 7 (vx vy wz h roll pitch yaw) |
    q - default 15 | dq 15 | last action 15 |          <- the 58 of DESIGN §4b (no contact bits)
    history t-1: ang_vel 3, gravity 3, q - default 15, dq 15, action 15 (51) |
    history t-2: the same 51

each block multiplied by its `obs_scale` from the spec. Action (15): a, target =
default + action_scale * a, in BODY_JOINTS[LOWER] order.

Runtime (`RLBackend(runtime=...)`): "onnx" runs the checkpoint's `policy.onnx` (written by
training next to the weights) in ONNX Runtime, "torch" runs the weights in PyTorch, "auto"
(default) takes ONNX Runtime when the checkpoint has `policy.onnx`, since it is the faster
of the two here (`python -m services.lbc.bench_runtime`: ~12 against ~50 us a call at batch
1 on one thread). The weights and spec are validated either way, and policy.onnx must be
the export of this checkpoint: training stores in the ONNX model's metadata
`model_digest` of the weights and config.json it exported (`MODEL_KEY`; the config less
its free provenance `extra`, as canonical JSON) and `weights_digest` of the weights alone
(`DIGEST_KEY`), and a file whose digests differ from the loaded checkpoint's is refused,
however close its actions: other weights, or the same weights under a changed activation
or spec (obs_scale included). Older exports carry only `DIGEST_KEY` (held to the weights
alone) or neither (held to the numeric check alone). Every file gets the numeric check
too, as a second guard (it is cheap and catches a graph that does not compute this MLP):
the graph must give the weights' actions to `ONNX_TOL` on probe observations. An ONNX file
that fails a check is refused under "onnx" and skipped, with a warning, under "auto".
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from common import robot

from .backend import Proprio
from .commands import FIELDS, NEUTRAL, Command

if TYPE_CHECKING:
    import torch

FORMAT: Final = "htd-lbc/1"
WEIGHTS_FILE: Final = "model.safetensors"
CONFIG_FILE: Final = "config.json"
ONNX_FILE: Final = "policy.onnx"
RUNTIMES: Final = ("auto", "onnx", "torch")
#: largest |action| difference allowed between policy.onnx and the weights (float32 graph
#: optimisations give ~4e-5 on the shipped student; other weights give ~0.1 and more)
ONNX_TOL: Final = 1e-3
#: policy.onnx metadata key holding `weights_digest` of the weights it was exported from
DIGEST_KEY: Final = "htd_weights_sha256"
#: policy.onnx metadata key holding `model_digest` of the weights and config.json it was
#: exported from (exports before it carry only DIGEST_KEY)
MODEL_KEY: Final = "htd_model_sha256"
log = logging.getLogger(__name__)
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


def onnx_session(directory: str | os.PathLike[str], threads: int = 1) -> Any | None:
    """An ONNX Runtime session on the checkpoint's policy.onnx (CPU, `threads` intra-op and 1
    inter-op thread, all graph optimisations); None when the file is missing. Raises
    CheckpointError when the file does not load."""
    path = Path(directory) / ONNX_FILE
    if not path.is_file():
        return None
    try:
        import onnxruntime as ort
    except (ImportError, OSError) as e:
        raise CheckpointError(f"onnxruntime cannot be imported: {e}") from e

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, threads)
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise CheckpointError(f"{path}: ONNX Runtime cannot load it: {e}") from e


def onnx_mismatch(sess: Any, policy: torch.nn.Module, n: int = 64) -> float:
    """Largest |action difference| between the ONNX graph and the torch weights on `n`
    probe observations (inf when the graph's inputs/outputs are not obs (B, 160) -> action)."""
    import torch

    obs = np.random.default_rng(0).standard_normal((n, OBS_DIM)).astype(np.float32)
    try:
        got = np.stack([sess.run(["action"], {"obs": o[None]})[0][0] for o in obs])
    except Exception:  # wrong names or shapes
        return float("inf")
    with torch.inference_mode():
        want = policy(torch.from_numpy(obs)).numpy()
    if got.shape != want.shape:
        return float("inf")
    return float(np.max(np.abs(got - want)))


class ObsBuilder:
    """Builds the 160-dim student observation; keeps the last action and 2 steps of history."""

    def __init__(self, obs_scale: dict[str, float] | None = None) -> None:
        self.scale = {n: 1.0 for n, _ in PROPRIO_BLOCKS} | {"command": 1.0}
        self.scale |= obs_scale or {}
        self.default = np.array(robot.DEFAULT_POSE[robot.LOWER])
        self.last_action = np.zeros(ACTION_DIM)
        self.history: deque[np.ndarray] = deque(maxlen=2)

    def proprio(self, p: Proprio) -> np.ndarray:
        """(51,) ang_vel, gravity, q - default, dq, last action; scaled."""
        s = self.scale
        return np.concatenate([
            p.base_ang_vel * s["ang_vel"], p.gravity * s["gravity"],
            (p.q[robot.LOWER] - self.default) * s["q"], p.dq[robot.LOWER] * s["dq"],
            self.last_action * s["action"],
        ])  # fmt: skip

    def reset(self, p: Proprio) -> None:
        self.last_action = np.zeros(ACTION_DIM)
        self.history.clear()
        now = self.proprio(p)
        self.history.extend([now, now])

    def build(self, cmd: Command, p: Proprio) -> np.ndarray:
        """(160,) float32 observation for this tick; call `push` with the action after."""
        if len(self.history) < 2:
            self.reset(p)
        now = self.proprio(p)
        c = cmd.as_array() * self.scale["command"]
        obs = np.concatenate([now[:6], c, now[6:], self.history[-1], self.history[-2]])
        self._now = now
        return obs.astype(np.float32)

    def push(self, action: np.ndarray) -> None:
        """Record this tick's action and shift the history."""
        self.history.append(self._now)
        self.last_action = np.asarray(action, np.float64).copy()


class RLBackend:
    """Runs a student checkpoint at 50 Hz (see the module docstring)."""

    name = "rl"

    def __init__(self, checkpoint: str | os.PathLike[str], threads: int = 1,
                 runtime: str = "auto") -> None:  # fmt: skip
        """threads: intra-op threads of torch (for this process) and of the ONNX session (a
        83k-parameter MLP at batch 1 is fastest on one: with torch's default, the core
        count, a call took ~1.1 ms at p50 on the busy 2-core dev machine against ~55 us on
        one thread, measured once); runtime: see the module docstring."""
        import torch

        if runtime not in RUNTIMES:
            raise CheckpointError(f"runtime {runtime!r}; valid: {', '.join(RUNTIMES)}")
        if threads > 0:
            torch.set_num_threads(threads)
        self._torch = torch
        self.policy, self.config = load_student_with_config(checkpoint)
        self.spec: dict[str, Any] = self.config["spec"]
        self.checkpoint = str(checkpoint)
        self.obs = ObsBuilder(self.spec.get("obs_scale"))
        self.default = np.array(robot.DEFAULT_POSE[robot.LOWER])
        self._run = None
        self.runtime = "torch"
        if runtime != "torch":
            self._use_onnx(runtime == "onnx", threads)

    def _use_onnx(self, required: bool, threads: int) -> None:
        sess, why = None, ""
        try:
            sess = onnx_session(self.checkpoint, threads)
            if sess is None:
                why = f"no {ONNX_FILE}"
            elif why := self._onnx_mismatch(sess):
                sess = None
        except CheckpointError as e:
            why = str(e)
        if sess is None:
            if required:
                raise CheckpointError(f"{self.checkpoint}: runtime 'onnx': {why}")
            log.warning("lbc rl: %s: %s; running the weights in torch", self.checkpoint, why)
            return
        self._run, self.runtime = sess.run, "onnx"

    def _onnx_mismatch(self, sess: Any) -> str:
        """Why `sess` is not the export of the loaded checkpoint ("" when it is)."""
        meta = sess.get_modelmeta().custom_metadata_map
        state = self.policy.state_dict()
        stored, have = meta.get(DIGEST_KEY), weights_digest(state)
        if stored is not None and stored != have:
            return (f"{ONNX_FILE} does not match {WEIGHTS_FILE} (exported from other weights: "
                    f"{DIGEST_KEY} {stored[:12]}... != {have[:12]}...)")  # fmt: skip
        model = meta.get(MODEL_KEY)
        if model is not None and model != (mhave := model_digest(state, self.config)):
            # every export with MODEL_KEY has DIGEST_KEY too: if it is there, the weights match
            what = "another config" if stored is not None else "another config or other weights"
            return (f"{ONNX_FILE} does not match {CONFIG_FILE} (exported with {what}: "
                    f"{MODEL_KEY} {model[:12]}... != {mhave[:12]}...)")  # fmt: skip
        if (err := onnx_mismatch(sess, self.policy)) > ONNX_TOL:
            return f"{ONNX_FILE} does not match {WEIGHTS_FILE} (max diff {err:.3g})"
        return ""

    def reset(self, p: Proprio) -> None:
        self.obs.reset(p)

    def act(self, cmd: Command, p: Proprio) -> np.ndarray:
        obs = self.obs.build(cmd, p)
        if self._run is not None:
            a = self._run(["action"], {"obs": obs[None]})[0][0].astype(np.float64)
        else:
            with self._torch.inference_mode():
                a = self.policy(self._torch.from_numpy(obs)[None])[0].numpy().astype(np.float64)
        a = np.where(np.isfinite(a), a, 0.0)
        self.obs.push(a)
        return self.default + ACTION_SCALE * a

    def detail(self) -> str:
        return f"rl ({self.runtime}): {self.checkpoint}"
