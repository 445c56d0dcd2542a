"""`htd bench train --json` prints one JSON object with one entry per model."""

from __future__ import annotations

import json

import pytest

from htd.cli import main


@pytest.mark.slow
def test_bench_train_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "train", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["bench"] == "train" and [m["model"] for m in out["models"]] == ["htd", "act"]
    for m in out["models"]:
        assert set(m) == {
            "model", "params_m", "samples_per_s", "data_wait_frac", "infer_ms_p50", "infer_ms_p99"
        }  # fmt: skip
        assert m["samples_per_s"] > 0 and 0 <= m["data_wait_frac"] < 1
        assert m["infer_ms_p50"] <= m["infer_ms_p99"]
    assert out["models"][0]["params_m"] == pytest.approx(4.654, abs=0.01)


def test_htd_bench_train_json_prints_one_object(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`--json` after the benchmark's name reaches it (argparse puts it in `rest`)."""
    import training.bench

    row = dict(model="htd", params_m=4.654, samples_per_s=1.0, data_wait_frac=0.01,
               infer_ms_p50=10.0, infer_ms_p99=20.0)  # fmt: skip
    stub = {"bench": "train", "threads": 2, "infer_threads": 1, "wall_s": 0.0, "models": [row]}
    monkeypatch.setattr(training.bench, "run", lambda: stub)
    assert main(["bench", "train", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0]) == stub
    assert main(["bench", "--json", "train"]) == 0
    assert json.loads(capsys.readouterr().out) == stub
    assert main(["bench", "train"]) == 0
    table = capsys.readouterr().out  # the shared printer: the models as rows
    assert "samples_per_s" in table and "wall_s: 0.0" in table
