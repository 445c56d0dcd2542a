"""`htd collect` (and `htd eval`) without running a profile: which tasks they accept, what
they tell the sim, and which episodes a stopped run cut short."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from common.config import ConfigError
from common.messages import EpisodeEvent
from htd.collect import build_profile, check_task, collect_main, collected, cut_short
from tests.conftest import htd_cmd


def test_the_empty_floor_is_no_task_to_collect_or_evaluate(tmp_path: Path) -> None:
    check_task("insert_t")
    with pytest.raises(ConfigError, match=r"'none' is the empty floor.*; valid: insert_t$"):
        check_task("none")
    with pytest.raises(ConfigError, match="'kitchen' is not a task; valid: insert_t"):
        check_task("kitchen")
    with pytest.raises(ConfigError, match="valid: insert_t"):  # refused before anything starts
        collect_main(task="none", episodes=1, out=str(tmp_path / "rec"))
    assert not (tmp_path / "rec").exists()


@pytest.mark.parametrize("verb", [["collect"], ["eval", "--checkpoint", "nowhere"]])
def test_cli_refuses_task_none_with_exit_2(verb: list[str]) -> None:
    r = subprocess.run(htd_cmd(*verb, "--task", "none"), capture_output=True, text=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "--task: 'none' is the empty floor" in r.stderr and "valid: insert_t" in r.stderr


def test_the_sim_is_told_how_many_episodes_to_run(tmp_path: Path) -> None:
    prof = build_profile("collect", "insert_t", 3, str(tmp_path), None, [], episodes=5)
    sim = next(s for s in prof.service if s.name == "sim")
    assert (sim.config["task"], sim.config["seed"], sim.config["episodes"]) == ("insert_t", 3, 5)


def test_episodes_started_and_not_finished_are_cut_short() -> None:
    started = {0: 10, 1: 11, 2: 12}
    results = [{"episode": 0, "seed": 10}, {"episode": 1, "seed": 11}]
    assert cut_short(started, results) == {2: 12}
    assert cut_short(started, [*results, {"episode": 2, "seed": 12}]) == {}


def test_only_stops_by_the_sims_rules_are_collected_episodes() -> None:
    """Like the sim's `episodes` limit: a start, the shutdown stop and the stop of an
    outside reset request are not collected episodes."""

    def ev(event: int, reason: str = "") -> EpisodeEvent:
        return EpisodeEvent(event=event, reason=reason.encode(), seed=3, episode=1)

    assert [collected(ev(1, r)) for r in ("done", "timeout", "fallen", "nan")] == [True] * 4
    assert not collected(ev(0))
    assert not collected(ev(1, "shutdown"))
    assert not collected(ev(1, "request"))
