"""The rl backend and its checkpoint contract (training/lbc/student.py, infer.py): layout,
loading, refusing a mismatching spec, the ONNX runtime and its checks."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import robot
from common.commands import NEUTRAL
from services.lbc.backend import Proprio
from services.lbc.rl import ObsBuilder, RLBackend
from training.lbc.infer import (
    DIGEST_KEY,
    MODEL_KEY,
    ONNX_TOL,
    export_onnx,
    onnx_mismatch,
    onnx_session,
)
from training.lbc.student import (
    OBS_BLOCKS,
    OBS_DIM,
    CheckpointError,
    expected_spec,
    load_student,
    make_policy,
    model_digest,
    save_student,
    weights_digest,
)

torch = pytest.importorskip("torch")


def proprio(seed: int = 0) -> Proprio:
    rng = np.random.default_rng(seed)
    q = np.array(robot.DEFAULT_POSE) + rng.normal(0, 0.05, robot.N_BODY)
    return Proprio(q, rng.normal(0, 0.5, robot.N_BODY), np.array([0, 0, 0.78]),
                   np.array([1.0, 0, 0, 0]), rng.normal(0, 0.1, 3), rng.normal(0, 0.1, 3),
                   np.array([0, 0, -1.0]), np.array([1.0, 0, 0, 0]))  # fmt: skip


def test_obs_layout_is_160_with_two_history_steps() -> None:
    assert OBS_DIM == 160 and sum(k for _, k in OBS_BLOCKS[:6]) == 58
    b = ObsBuilder()
    p0, p1 = proprio(0), proprio(1)
    o0 = b.build(NEUTRAL, p0)
    b.push(np.full(15, 0.5))
    o1 = b.build(NEUTRAL._replace(vx=0.3), p1)
    assert o0.shape == o1.shape == (160,) and o1.dtype == np.float32
    assert np.allclose(o1[0:3], p1.base_ang_vel) and np.allclose(o1[3:6], p1.gravity)
    assert np.allclose(o1[6:13], [0.3, 0, 0, 0.72, 0, 0, 0])
    assert np.allclose(o1[13:28], p1.q[:15] - np.array(robot.DEFAULT_POSE[:15]))
    assert np.allclose(o1[43:58], 0.5)  # last action
    assert np.allclose(o1[58:109], o0[np.r_[0:6, 13:58]], atol=1e-6)  # t-1 = previous proprio
    assert np.allclose(o0[58:109], o0[109:160])  # history filled with the first frame


def test_round_trip_and_targets(tmp_path: Path) -> None:
    pol = make_policy([32, 32])
    save_student(tmp_path / "ck", pol, [32, 32], extra={"source": "test"})
    be = RLBackend(tmp_path / "ck")
    p = proprio()
    be.reset(p)
    q = be.act(NEUTRAL, p)
    assert q.shape == (15,) and np.all(np.isfinite(q))
    with torch.no_grad():
        a = pol(torch.from_numpy(ObsBuilder().build(NEUTRAL, p))[None])[0].numpy()
    assert np.allclose(q, np.array(robot.DEFAULT_POSE[:15]) + 0.25 * a, atol=1e-5)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("obs_dim", 60, "obs_dim 60 != 160"),
        ("action_scale", 0.5, "action_scale"),
        ("joint_order", list(robot.BODY_JOINTS[1:16]), "joint_order"),
        ("obs_layout", [["ang_vel", 3], ["contact", 2]], "obs_layout"),
    ],
)
def test_mismatching_spec_is_refused(tmp_path: Path, key: str, value: object, match: str) -> None:
    spec = expected_spec() | {key: value}
    save_student(tmp_path / "ck", make_policy([16]), [16], spec=spec)
    with pytest.raises(CheckpointError, match=match):
        load_student(tmp_path / "ck")


def test_wrong_weights_and_missing_files_are_refused(tmp_path: Path) -> None:
    save_student(tmp_path / "ck", make_policy([16]), [16])
    meta = json.loads((tmp_path / "ck" / "config.json").read_text())
    meta["policy"]["hidden"] = [64]
    (tmp_path / "ck" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="weights do not fit"):
        load_student(tmp_path / "ck")
    with pytest.raises(CheckpointError, match="not an LBC checkpoint"):
        load_student(tmp_path / "nothing")


def test_the_backend_runs_on_one_torch_thread_by_default() -> None:
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        RLBackend("training/lbc/checkpoints/student")
        assert torch.get_num_threads() == 1
        torch.set_num_threads(2)
        RLBackend("training/lbc/checkpoints/student", threads=0)  # 0: leave it as it is
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_runtime_bench_times_torch_and_matches_its_outputs() -> None:
    import torch

    from services.lbc.bench_runtime import run_bench

    before = torch.get_num_threads()
    try:
        r = run_bench(runs=1, calls=40, block=20)
    finally:
        torch.set_num_threads(before)
    for name in ("torch_no_grad", "torch_inference_mode"):
        assert r[name]["p50_us"] > 0 and r[name]["p99_us"] >= r[name]["p50_us"]
    assert r["torch_inference_mode"]["max_abs_diff"] == 0.0  # the same numbers as no_grad
    ort = r["onnxruntime"]
    assert ort is not None and ort["max_abs_diff"] < 1e-4  # onnxruntime is a dependency


def _with_onnx(tmp_path: Path) -> tuple[Path, Any]:  # torch: a module-level importorskip
    pol = make_policy([32, 32])
    d = save_student(tmp_path / "ck", pol, [32, 32])
    assert export_onnx(pol, d / "policy.onnx")
    return d, pol


def test_auto_runtime_runs_the_onnx_graph_with_the_weights_actions(tmp_path: Path) -> None:
    d, pol = _with_onnx(tmp_path)
    onnx_be, torch_be = RLBackend(d), RLBackend(d, runtime="torch")
    assert onnx_be.runtime == "onnx" and torch_be.runtime == "torch"
    assert "rl (onnx)" in onnx_be.detail()
    rng = np.random.default_rng(1)
    p = proprio()
    onnx_be.reset(p)
    torch_be.reset(p)
    for _ in range(5):  # the history and last action evolve identically
        cmd = NEUTRAL._replace(vx=float(rng.uniform(-0.5, 0.5)))
        np.testing.assert_allclose(onnx_be.act(cmd, p), torch_be.act(cmd, p), atol=1e-5)


def test_onnx_that_disagrees_with_the_weights_is_refused_or_skipped(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    d, pol = _with_onnx(tmp_path)
    other = make_policy([32, 32])  # new weights, the old policy.onnx left behind
    save_file({k: v.contiguous() for k, v in other.state_dict().items()},
              str(d / "model.safetensors"))  # fmt: skip
    with pytest.raises(CheckpointError, match="policy.onnx does not match model.safetensors"):
        RLBackend(d, runtime="onnx")
    assert RLBackend(d).runtime == "torch"  # auto: the weights, in torch
    (d / "policy.onnx").unlink()
    assert RLBackend(d).runtime == "torch"
    with pytest.raises(CheckpointError, match="runtime 'onnx': no policy.onnx"):
        RLBackend(d, runtime="onnx")
    (d / "policy.onnx").write_bytes(b"not onnx")
    with pytest.raises(CheckpointError, match="ONNX Runtime cannot load it"):
        RLBackend(d, runtime="onnx")
    with pytest.raises(CheckpointError, match="runtime 'tensorrt'; valid: auto, onnx, torch"):
        RLBackend(d, runtime="tensorrt")


def _nudged(state: dict[str, Any]) -> dict[str, Any]:
    """A copy of `state` with one bias one float32 step up: a near-identical stale export."""
    b = state["net.0.bias"].clone()
    b[0] = float(np.nextafter(np.float32(b[0]), np.float32(np.inf)))
    return state | {"net.0.bias": b}


def _onnx_meta(d: Path) -> dict[str, str]:
    sess = onnx_session(d)
    assert sess is not None
    return dict(sess.get_modelmeta().custom_metadata_map)


def test_weights_digest_is_stable_and_changes_with_any_weight(tmp_path: Path) -> None:
    pol = make_policy([32, 32])
    digest = weights_digest(pol.state_dict())
    assert len(digest) == 64 and digest == weights_digest(pol.state_dict())
    loaded, _ = load_student(save_student(tmp_path / "ck", pol, [32, 32]))
    assert weights_digest(loaded.state_dict()) == digest  # through model.safetensors
    reordered = dict(reversed(list(pol.state_dict().items())))
    assert weights_digest(reordered) == digest  # key order does not matter
    state = pol.state_dict()
    assert weights_digest(_nudged(state)) != digest  # one element, one ulp
    w = state["net.0.weight"]
    for changed in (
        state | {"net.0.weight": w.double()},  # dtype
        state | {"net.0.weight": w.reshape(w.shape[1], w.shape[0])},  # shape, same bytes
        {("x" + k if k == "obs_std" else k): v for k, v in state.items()},  # a name
    ):
        assert weights_digest(changed) != digest


def _refused_then_torch(d: Path, why: str, warning: str, caplog: pytest.LogCaptureFixture) -> None:
    """policy.onnx in `d` is refused under runtime "onnx" (`why`, a regex) and skipped, with
    `warning` logged, under "auto", which runs the checkpoint in torch."""
    with pytest.raises(CheckpointError, match=rf"runtime 'onnx': {why}"):
        RLBackend(d, runtime="onnx")
    with caplog.at_level("WARNING", logger="training.lbc.infer"):
        assert RLBackend(d).runtime == "torch"
    assert warning in caplog.text


def test_onnx_exported_from_other_weights_is_refused_however_close(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d, pol = _with_onnx(tmp_path)
    assert _onnx_meta(d)[DIGEST_KEY] == weights_digest(pol.state_dict())
    nudged = make_policy([32, 32])
    nudged.load_state_dict(_nudged(pol.state_dict()))
    save_student(d, nudged, [32, 32])  # re-saved weights, the old policy.onnx left behind
    assert onnx_mismatch(onnx_session(d), nudged) < ONNX_TOL  # the numeric check would pass
    why = r"policy.onnx does not match model.safetensors \(exported from other weights: "
    _refused_then_torch(d, rf"{why}htd_weights_sha256 ", "exported from other weights", caplog)


def test_onnx_without_the_digest_is_held_to_the_numeric_check(tmp_path: Path) -> None:
    import onnx

    d, pol = _with_onnx(tmp_path)
    model = onnx.load(str(d / "policy.onnx"))  # as exported before the digest existed
    del model.metadata_props[:]
    onnx.save(model, str(d / "policy.onnx"))
    assert DIGEST_KEY not in _onnx_meta(d)
    assert RLBackend(d, runtime="onnx").runtime == "onnx"
    nudged = make_policy([32, 32])
    nudged.load_state_dict(_nudged(pol.state_dict()))
    save_student(d, nudged, [32, 32])  # within ONNX_TOL: nothing tells it apart
    assert RLBackend(d, runtime="onnx").runtime == "onnx"
    save_student(d, make_policy([32, 32]), [32, 32])
    with pytest.raises(CheckpointError, match=r"does not match model.safetensors \(max diff"):
        RLBackend(d, runtime="onnx")
    assert RLBackend(d).runtime == "torch"


def test_the_shipped_student_runs_on_onnx_runtime_by_default() -> None:
    be = RLBackend("training/lbc/checkpoints/student")
    assert be.runtime == "onnx"
    meta, state = _onnx_meta(Path(be.checkpoint)), be.student.policy.state_dict()
    assert meta[DIGEST_KEY] == weights_digest(state)  # exported with it
    assert meta[MODEL_KEY] == model_digest(state, be.student.config)  # and its config


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint with its policy.onnx, exported once for the tests that copy it."""
    pol = make_policy([32, 32])
    d = save_student(tmp_path_factory.mktemp("exported") / "ck", pol, [32, 32])
    assert export_onnx(pol, d / "policy.onnx")
    return d


def _copy(exported: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(exported, tmp_path / "ck"))


def _edit_config(d: Path, edit: Any) -> None:
    meta = json.loads((d / "config.json").read_text())
    edit(meta)
    (d / "config.json").write_text(json.dumps(meta, indent=2))


def test_model_digest_covers_weights_and_config_but_not_extra(exported: Path) -> None:
    pol, _ = load_student(exported)
    state = pol.state_dict()
    config = json.loads((exported / "config.json").read_text())
    digest = model_digest(state, config)
    assert len(digest) == 64 and digest != weights_digest(state)
    assert _onnx_meta(exported)[MODEL_KEY] == digest  # what export_onnx stored
    reordered = json.loads(json.dumps(dict(reversed(list(config.items())))))
    reordered["spec"] = dict(reversed(list(reordered["spec"].items())))
    assert model_digest(state, reordered) == digest  # key order does not matter
    assert model_digest(state, config | {"extra": {"note": "provenance"}}) == digest
    assert model_digest(_nudged(state), config) != digest  # one weight, one ulp
    spec = config["spec"]
    pose = [spec["default_pose"][0] + 5e-7, *spec["default_pose"][1:]]
    for changed in (
        config | {"policy": {"hidden": [32, 32], "activation": "relu"}},
        config | {"spec": spec | {"obs_scale": {"dq": 0.05}}},
        config | {"spec": spec | {"action_scale": 0.2500000001}},
        config | {"spec": spec | {"default_pose": pose}},
        config | {"format": "htd-lbc/2"},
    ):
        assert model_digest(state, changed) != digest


def _relu(meta: dict[str, Any]) -> None:
    meta["policy"]["activation"] = "relu"


def _obs_scale(meta: dict[str, Any]) -> None:
    meta["spec"]["obs_scale"] = {"dq": 0.05, "command": 2.0}


def _pose(meta: dict[str, Any]) -> None:  # within check_spec's 1e-6: it loads
    meta["spec"]["default_pose"][3] += 5e-7


def _action_scale(meta: dict[str, Any]) -> None:  # np.isclose to 0.25: it loads
    meta["spec"]["action_scale"] = 0.2500000001


@pytest.mark.parametrize("edit", [_relu, _obs_scale, _pose, _action_scale])
def test_onnx_exported_with_another_config_is_refused_or_skipped(
    exported: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, edit: Any
) -> None:
    d = _copy(exported, tmp_path)
    weights = (d / "model.safetensors").read_bytes()
    _edit_config(d, edit)  # the same weights, the old policy.onnx left behind
    policy, _ = load_student(d)  # the changed config is a valid checkpoint
    if edit is not _relu:  # outside the graph or within tolerances: the numbers agree
        assert onnx_mismatch(onnx_session(d), policy) < ONNX_TOL
    why = r"policy.onnx does not match config.json \(exported with another config: "
    _refused_then_torch(d, rf"{why}htd_model_sha256 ", "exported with another config", caplog)
    assert (d / "model.safetensors").read_bytes() == weights


def test_onnx_stays_with_a_reformatted_config_or_new_provenance(
    exported: Path, tmp_path: Path
) -> None:
    d = _copy(exported, tmp_path)
    meta = json.loads((d / "config.json").read_text())
    meta = dict(reversed(list(meta.items()))) | {"extra": {"note": "re-labelled"}}
    (d / "config.json").write_text(json.dumps(meta))  # no indent, other key order
    assert RLBackend(d, runtime="onnx").runtime == "onnx"


def test_onnx_with_only_the_weights_digest_keeps_the_weights_check(
    exported: Path, tmp_path: Path
) -> None:
    import onnx

    d = _copy(exported, tmp_path)
    model = onnx.load(str(d / "policy.onnx"))  # as exported before MODEL_KEY existed
    props = {p.key: p.value for p in model.metadata_props}
    del model.metadata_props[:]
    onnx.helper.set_model_props(model, {k: v for k, v in props.items() if k != MODEL_KEY})
    onnx.save(model, str(d / "policy.onnx"))
    assert DIGEST_KEY in _onnx_meta(d) and MODEL_KEY not in _onnx_meta(d)
    assert RLBackend(d, runtime="onnx").runtime == "onnx"
    _edit_config(d, _obs_scale)  # the config is not covered by such a file
    assert RLBackend(d, runtime="onnx").runtime == "onnx"
    pol, _ = load_student(d)
    nudged = make_policy([32, 32])
    nudged.load_state_dict(_nudged(pol.state_dict()))
    save_student(d, nudged, [32, 32])  # the weights are
    with pytest.raises(CheckpointError, match=r"exported from other weights: htd_weights_sha256"):
        RLBackend(d, runtime="onnx")
    assert RLBackend(d).runtime == "torch"


def test_export_takes_the_config_given_or_the_one_beside_it(tmp_path: Path) -> None:
    pol = make_policy([16])
    d = save_student(tmp_path / "ck", pol, [16])
    config = json.loads((d / "config.json").read_text())
    assert export_onnx(pol, d / "policy.onnx", config | {"extra": {"x": 1}})
    assert _onnx_meta(d)[MODEL_KEY] == model_digest(pol.state_dict(), config)
    assert RLBackend(d, runtime="onnx").runtime == "onnx"
    assert not export_onnx(pol, tmp_path / "elsewhere.onnx")  # no config.json there
    assert not (tmp_path / "elsewhere.onnx").exists()


def test_auto_runtime_falls_back_to_torch_without_onnxruntime(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import sys

    d, _ = _with_onnx(tmp_path)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import raises ImportError
    assert RLBackend(d).runtime == "torch"
    with pytest.raises(CheckpointError, match="onnxruntime cannot be imported"):
        RLBackend(d, runtime="onnx")


def test_a_failed_export_keeps_the_old_onnx_and_leaves_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d, _ = _with_onnx(tmp_path)
    before = (d / "policy.onnx").read_bytes()

    def broken(model: object, args: object, f: str, **kw: object) -> None:
        Path(f).write_bytes(b"half a graph")
        raise RuntimeError("exporter crashed")

    monkeypatch.setattr(torch.onnx, "export", broken)
    assert not export_onnx(make_policy([32, 32]), d / "policy.onnx")
    assert (d / "policy.onnx").read_bytes() == before
    assert not (d / "policy.onnx.tmp").exists()
