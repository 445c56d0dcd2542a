"""`htd bench train --json` prints one JSON object with one entry per model."""

from __future__ import annotations

import json

import pytest

from training.bench import bench_main


@pytest.mark.slow
def test_bench_train_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(json=True) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["bench"] == "train" and [m["model"] for m in out["models"]] == ["htd", "act"]
    for m in out["models"]:
        assert set(m) == {
            "model", "params_m", "samples_per_s", "data_wait_frac", "infer_ms_p50", "infer_ms_p99"
        }  # fmt: skip
        assert m["samples_per_s"] > 0 and 0 <= m["data_wait_frac"] < 1
        assert m["infer_ms_p50"] <= m["infer_ms_p99"]
    assert out["models"][0]["params_m"] == pytest.approx(4.654, abs=0.01)
