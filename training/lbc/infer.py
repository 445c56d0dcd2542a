"""Running a student checkpoint (student.py): in ONNX Runtime or in PyTorch, and the ONNX
export that training writes beside the weights.

`StudentRuntime(checkpoint, runtime=...)`: "onnx" runs the checkpoint's `policy.onnx` in
ONNX Runtime, "torch" runs the weights in PyTorch, "auto" (default) takes ONNX Runtime when
the checkpoint has `policy.onnx`, since it is the faster of the two here
(`python -m services.lbc.bench_runtime`: ~12 against ~50 us a call at batch 1 on one
thread). The weights and spec are validated either way, and policy.onnx must be the export
of this checkpoint: `export_onnx` stores in the ONNX model's metadata `model_digest` of the
weights and config.json it exported (`MODEL_KEY`; the config less its free provenance
`extra`, as canonical JSON) and `weights_digest` of the weights alone (`DIGEST_KEY`), and a
file whose digests differ from the loaded checkpoint's is refused, however close its
actions: other weights, or the same weights under a changed activation or spec (obs_scale
included). Older exports carry only `DIGEST_KEY` (held to the weights alone) or neither
(held to the numeric check alone). Every file gets the numeric check too, as a second guard
(it is cheap and catches a graph that does not compute this MLP): the graph must give the
weights' actions to `ONNX_TOL` on probe observations. An ONNX file that fails a check is
refused under "onnx" and skipped, with a warning, under "auto".
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from .student import (
    CONFIG_FILE,
    OBS_DIM,
    ONNX_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    load_student_with_config,
    model_digest,
    weights_digest,
)

if TYPE_CHECKING:
    import torch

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


def export_onnx(
    policy: torch.nn.Module, path: Path, config: Mapping[str, Any] | None = None
) -> bool:
    """policy.onnx (input "obs" (B, 160), output "action" (B, 15)), carrying in its metadata
    `weights_digest` of the exported weights under `DIGEST_KEY` and `model_digest`
    of the weights and the checkpoint's config under `MODEL_KEY` (the rl backend refuses
    it beside other weights or another config). config: the checkpoint's config.json as
    parsed; default: the config.json in `path`'s folder, read here. False without onnx or
    when the export fails (the old file, if any, is kept)."""
    try:
        import onnx
    except ImportError:
        return False
    import torch

    try:
        for name in ("onnx_ir", "onnxscript"):  # their INFO lines flood the training log
            logging.getLogger(name).setLevel(logging.WARNING)
        if config is None:
            config = json.loads((path.parent / CONFIG_FILE).read_text())
        state = policy.state_dict()
        digests = {DIGEST_KEY: weights_digest(state),
                   MODEL_KEY: model_digest(state, config)}  # fmt: skip
        tmp = path.with_name(path.name + ".tmp")
        batch = torch.export.Dim("batch")
        torch.onnx.export(policy.eval(), (torch.zeros(2, OBS_DIM),), str(tmp),
                          input_names=["obs"], output_names=["action"], verbose=False,
                          dynamic_shapes={"obs": {0: batch}}, dynamo=True,
                          external_data=False)  # fmt: skip
        model = onnx.load(str(tmp))
        props = {p.key: p.value for p in model.metadata_props} | digests
        onnx.helper.set_model_props(model, props)
        onnx.save(model, str(tmp))
        os.replace(tmp, path)
    except Exception as e:  # noqa: BLE001 (export is optional; the safetensors is the product)
        log.warning("ONNX export failed: %s", e)
        path.with_name(path.name + ".tmp").unlink(missing_ok=True)
        return False
    return True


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


class StudentRuntime:
    """A student checkpoint, loaded and validated, run in ONNX Runtime or PyTorch (see the
    module docstring): `runtime(obs)` gives the raw action of one (160,) observation."""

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

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """(15,) float64 action of a (160,) float32 observation."""
        if self._run is not None:
            a: np.ndarray = self._run(["action"], {"obs": obs[None]})[0][0].astype(np.float64)
            return a
        with self._torch.inference_mode():
            return self.policy(self._torch.from_numpy(obs)[None])[0].numpy().astype(np.float64)
