"""`htd eval`: seeds, the eval profile, the summary and the comparison table; end to end
(slow) on the real lockstep chain with a tiny untrained checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common import messages as m
from common.config import ConfigError
from htd.eval import (
    EVAL_SEED0,
    build_eval_profile,
    eval_main,
    eval_seeds,
    interrupted,
    sim_exited,
    summarize,
    table,
)
from services.policy.random_checkpoint import random_checkpoint
from training.episodes import read_metadata
from training.models import preset
from training.synthetic_episodes import tiny_model

torch.set_num_threads(1)


def test_eval_seeds_are_disjoint_from_collection_seeds() -> None:
    assert eval_seeds(3) == [EVAL_SEED0, EVAL_SEED0 + 1, EVAL_SEED0 + 2] == [1_000_000, 1_000_001,
                                                                            1_000_002]  # fmt: skip
    assert eval_seeds(1, [1_000_007, 1_000_003]) == [1_000_007, 1_000_003]
    with pytest.raises(ConfigError, match="collection seeds"):
        eval_seeds(1, [0, 1])
    assert eval_seeds(1, [0, 1], any_seed=True) == [0, 1]  # --operator: the demonstrator
    with pytest.raises(ConfigError, match="duplicates"):
        eval_seeds(1, [EVAL_SEED0, EVAL_SEED0])
    with pytest.raises(ConfigError, match="episodes"):
        eval_seeds(0)


def test_the_eval_profile_puts_the_policy_in_teleops_place(tmp_path: Path) -> None:
    p = build_eval_profile("insert_t", str(tmp_path), [EVAL_SEED0 + 4, EVAL_SEED0 + 1],
                           overrides=["sim.episode_s=2.0", "bus.rendezvous=tcp/127.0.0.1:7999"],
                           record=str(tmp_path / "rec"))  # fmt: skip
    specs = {s.name: s for s in p.service}
    assert p.clock == "lockstep" and "teleop" not in specs
    assert set(specs) == {"sim", "lbc", "ik", "retarget", "policy", "recorder"}
    sim = p.resolved(specs["sim"])
    assert sim["required"] == {"policy": 50.0, "lbc": 50.0, "ik": 50.0, "retarget": 50.0}
    assert sim["seed"] == EVAL_SEED0 + 4 and sim["episode_s"] == 2.0
    # the sim runs the seeds in turn and holds after the last (no requests, no episode
    # after it: a recording holds exactly the evaluated episodes)
    assert sim["seeds"] == [EVAL_SEED0 + 4, EVAL_SEED0 + 1] and sim["episodes"] == 2
    assert p.resolved(specs["policy"])["checkpoint"] == str(tmp_path.resolve())
    assert "recorder" in specs["policy"].after
    # a restarted sim would start the seed list over and run seeds twice
    assert not specs["sim"].restart and specs["lbc"].restart
    assert p.bus.rendezvous == "tcp/127.0.0.1:7999"
    with pytest.raises(ConfigError, match="no service 'teleop'"):
        build_eval_profile("insert_t", str(tmp_path), [EVAL_SEED0], overrides=["teleop.task=x"])


def test_summary_and_table() -> None:
    rows = [{"seed": EVAL_SEED0 + i, "success": s, "score": x}
            for i, (s, x) in enumerate([(True, 1.0), (False, 0.5), (False, 0.0)])]  # fmt: skip
    s = summarize("insert_t", "ckpt", rows)
    assert s["episodes"] == 3 and s["success_rate"] == pytest.approx(1 / 3)
    assert s["score_mean"] == pytest.approx(0.5) and s["score_sem"] == pytest.approx(0.5 / 3**0.5)
    assert summarize("t", "c", [])["success_rate"] == 0.0
    text = table([s, {**s, "checkpoint": "other"}])
    assert text.splitlines()[0].startswith("checkpoint") and "0.500 ± 0.289" in text
    assert "best_mean" not in s  # no stage reports: no best score


def test_stage_reports_give_the_best_score_and_the_stages_reached() -> None:
    """The sim's episode/stages reports go into the results (in either order with the stop
    event) and the summary: the best score during the episode and each stage's rate."""
    from common.membus import MemBus
    from htd.eval import EpisodeTally

    bus = MemBus()
    tally = EpisodeTally([EVAL_SEED0, EVAL_SEED0 + 1], progress=False,
                         stages=bus.subscriber(m.EPISODE_STAGES, mode="fifo"))  # fmt: skip
    pub = bus.publisher(m.EPISODE_STAGES)

    def report(ep: int, seed: int, best: float, first: list[float]) -> None:
        pub.put(m.EpisodeStages(episode=ep, seed=seed, best=best, names=b"reached,lifted",
                                levels=np.array([0.2, 0.6]), first_s=np.array(first)),
                sim_ns=0)  # fmt: skip

    def event(ep: int, seed: int, kind: int, score: float = 0.0) -> m.EpisodeEvent:
        return m.EpisodeEvent.decode(m.EpisodeEvent(event=kind, task=b"insert_t", seed=seed,
            episode=ep, success=0, score=score, reason=b"timeout" if kind else b"").encode(
            sim_ns=1))  # fmt: skip

    report(0, EVAL_SEED0, 0.6, [1.5, 4.0])
    tally.see(event(0, EVAL_SEED0, 0))
    tally.see(event(0, EVAL_SEED0, 1, 0.2))
    tally.see(event(1, EVAL_SEED0 + 1, 0))
    tally.see(event(1, EVAL_SEED0 + 1, 1, 0.0))
    report(1, EVAL_SEED0 + 1, 0.2, [2.0, -1.0])  # after its stop
    tally.take_stages()
    r = tally.results
    assert r[0]["best"] == 0.6 and r[0]["stages"] == {"reached": 1.5, "lifted": 4.0}
    assert r[1]["best"] == 0.2 and r[1]["stages"] == {"reached": 2.0, "lifted": None}
    s = summarize("insert_t", "ckpt", r)
    assert s["best_mean"] == pytest.approx(0.4) and s["score_mean"] == pytest.approx(0.1)
    assert s["stage_rates"] == {"reached": 1.0, "lifted": 0.5}
    assert "reached 1.00 lifted 0.50" in table([s])


@pytest.mark.slow
def test_eval_end_to_end_with_compare_and_recording(
    tmp_path: Path, rendezvous: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = preset("htd", **tiny_model())
    a = random_checkpoint(tmp_path / "a", cfg, seed=0)
    b = random_checkpoint(tmp_path / "b", cfg, seed=1)
    seeds = [EVAL_SEED0 + 5, EVAL_SEED0 + 2]  # not consecutive
    over = ["sim.episode_s=0.3", f"bus.rendezvous={rendezvous}"]
    rec = tmp_path / "rec"
    rc = eval_main("insert_t", None, seeds=seeds, as_json=True, compare=[str(a), str(b)],
                   overrides=over, timeout_s=240, record=str(rec))  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0, out
    assert out["seeds"] == seeds and len(out["results"]) == 2
    for r in out["results"]:
        assert [e["seed"] for e in r["per_episode"]] == seeds
        assert all(e["reason"] in ("timeout", "fallen", "done") for e in r["per_episode"])
        assert 0.0 <= r["success_rate"] <= 1.0 and "error" not in r
    # the recording: one complete file per evaluated episode, none cut short or extra
    files = sorted(p for p in rec.rglob("*.mcap") if not p.name.endswith(".foxglove.mcap"))
    meta = [read_metadata(f)["episode"] for f in files]
    assert sorted(int(e["seed"]) for e in meta) == sorted(seeds * 2), meta
    assert all(e["complete"] == "true" and e["operator"] == "policy" for e in meta), meta


def test_an_outside_reset_request_ends_the_evaluation_with_a_reason() -> None:
    """The sim runs the seed list in turn and a request does not advance it, so after an
    outside request's stop the run's seeds never come: eval stops and says why (it used to
    wait for ever)."""
    from common.messages import EpisodeEvent

    def ev(event: int, reason: str) -> EpisodeEvent:
        return EpisodeEvent(event=event, reason=reason.encode(), seed=1_000_007, episode=2)

    why = interrupted(ev(1, "request"))
    assert "episode 2 (seed 1000007)" in why and "sim/reset request" in why
    assert interrupted(ev(1, "done")) == interrupted(ev(1, "shutdown")) == ""
    assert interrupted(ev(0, "")) == ""


def test_a_sim_exit_ends_the_evaluation_naming_the_seeds_left() -> None:
    """The sim is not restarted (it would start the seed list over), so eval stops at its
    exit and says which seeds are left to evaluate."""
    why = sim_exited(-11, [EVAL_SEED0 + 4, EVAL_SEED0 + 1, EVAL_SEED0 + 9], 1)
    assert "exited (code -11) after 1 of 3 seeds" in why
    assert why.endswith(f"--seeds {EVAL_SEED0 + 1} {EVAL_SEED0 + 9}")
