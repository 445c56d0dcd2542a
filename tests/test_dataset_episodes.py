"""MCAP episodes -> 30 Hz frames -> chunk samples, on hand-made and synthetic recordings."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common import messages as m
from services.recorder.recorder import Recorder
from services.recorder.service import RecorderConfig
from tests.helpers import dataset_cfg, latest_at, session_file
from training import episodes as episodes_mod
from training.dataset import ChunkDataset, StepSampler, episode_stats, split_episodes
from training.episodes import (
    Window,
    episode_events,
    episode_windows,
    is_complete,
    judged_by_events,
    load_episode,
    load_file_episodes,
    read_metadata,
    tick_times_ns,
)
from training.models import preset
from training.processor import build_observation
from training.synthetic_episodes import EpisodeWriter, write_synthetic_episode
from training.train import wanted

MS = 1_000_000
CFG = dataset_cfg()


def _write_handmade(path: Path) -> None:
    """Streams at irregular sim stamps whose values are their own index k.

    cmd/body.vel[0] = k at stamps 0, 10, 40, 45, 100, 100 (a second, later-received message
    at the same stamp, k=5), 170, 210 ms; state/joints.q[0] = k every 20 ms; the camera's
    pixels = k every 35 ms. The joint message stamped 60 ms is received last (log order).
    """
    cmd_stamps = [0, 10, 40, 45, 100, 100, 170, 210]
    with EpisodeWriter(path) as w:
        for k, t in enumerate(cmd_stamps):
            w.write(m.CMD_BODY, m.BodyCommand(vel=[k, 0, 0], height=0.7), t * MS, 10**18 + t * MS)
            w.write(m.CMD_WRIST, m.WristCommand(quat=[[1, 0, 0, 0]] * 2), t * MS)
            w.write(m.CMD_HAND, m.HandCommand(keypoints=np.full((2, 21, 3), k)), t * MS)
        late = None
        for k in range(12):  # 0 .. 220 ms
            msg = m.JointState(q=np.full(53, float(k)))
            if k == 3:
                late = msg
                continue
            w.write(m.JOINTS, msg, 20 * k * MS)
            w.write(m.BASE, m.BaseState(gravity=[0, 0, -1.0]), 20 * k * MS)
        assert late is not None
        w.write(m.JOINTS, late, 60 * MS)
        w.write(m.BASE, m.BaseState(gravity=[0, 0, -1.0]), 60 * MS)
        for k in range(7):  # 0 .. 210 ms
            rgb = np.full((32, 32, 3), k, np.uint8)
            w.write(m.CAMERA_HEAD_LEFT, m.Image(rgb=rgb), 35 * k * MS)


def test_tick_times_follow_the_lockstep_rounding() -> None:
    # 30 Hz over 200 Hz physics: the first 5 ms step at or after k / 30 s
    t = tick_times_ns(0, 210 * MS, 30.0) // MS
    assert t.tolist() == [0, 35, 70, 100, 135, 170, 200]
    assert (tick_times_ns(36 * MS, 136 * MS, 30.0) // MS).tolist() == [70, 100, 135]


def test_resampling_takes_the_newest_message_at_or_before_each_tick(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    _write_handmade(path)
    ep = load_episode(path, CFG)
    a = ep.arrays
    # the window ends at the earliest last stamp (camera and commands: 210 / 210 ms)
    assert (a["t_ns"] // MS).tolist() == [0, 35, 70, 100, 135, 170, 200]
    # commands: newest stamp <= tick; at 100 ms two messages -> the later-received (k=5)
    assert a["act_base"][:, 0].tolist() == [0, 1, 3, 5, 5, 6, 6]
    assert a["act_hand"][:, 0].tolist() == [0, 1, 3, 5, 5, 6, 6]
    # joints every 20 ms, the 60 ms one received out of order: floor(t / 20)
    assert a["proprio_body"][:, 0].tolist() == [0, 1, 3, 5, 6, 8, 10]
    # camera every 35 ms
    assert a["head_left"][:, 0, 0, 0].tolist() == [0, 1, 2, 2, 3, 4, 5]
    # identity rotation -> 6D = first two columns of I
    assert a["act_wrist"][0].tolist() == [0, 0, 0, 1, 0, 0, 0, 1, 0] * 2
    assert a["act_torso"][0].tolist() == pytest.approx([0, 0, 0, 0.7])


def test_chunks_are_the_future_commands_and_padding_repeats_the_last(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    _write_handmade(path)
    ep = load_episode(path, CFG)
    stats = episode_stats([ep])
    ds = ChunkDataset([ep], stats, CFG)
    assert len(ds) == len(ep) - 1 == 6
    mean, std = stats["act_base"]["mean"][0], stats["act_base"]["std"][0]

    def vx(j: int) -> list[float]:
        return [round(v, 4) for v in (ds[j]["act_base"][:, 0] * std + mean).tolist()]

    # frame vx values [0, 1, 3, 5, 5, 6, 6]; chunk of frame t = frames t+1 .. t+3
    assert vx(0) == [1, 3, 5]
    assert vx(3) == [5, 6, 6]
    assert ds[3]["pad_mask"].tolist() == [False, False, False]
    assert vx(4) == [6, 6, 6] and ds[4]["pad_mask"].tolist() == [False, False, True]
    assert vx(5) == [6, 6, 6] and ds[5]["pad_mask"].tolist() == [False, True, True]
    assert ds[0]["head_left"].shape == (3, 32, 32)


def test_build_observation_matches_the_dataset(tmp_path: Path) -> None:
    """The policy's path (live messages -> build_observation) equals the training samples."""
    cfg = preset("htd", image_hw=(32, 40), horizon=4)
    path = write_synthetic_episode(tmp_path / "ep.mcap", seed=3, seconds=1.0, camera_hw=(48, 64))
    ep = load_episode(path, cfg)
    stats = episode_stats([ep])
    ds = ChunkDataset([ep], stats, cfg)
    for t in (0, 7, 20):
        obs = build_observation(latest_at(path, int(ep.arrays["t_ns"][t])), stats, cfg)
        sample = ds[t]
        assert set(obs) == {*cfg.cameras, "proprio_body", "proprio_hand", "hand_force", "tactile"}
        for k, v in obs.items():
            assert torch.equal(v, sample[k]), k
    assert sample["future_tactile"].shape == (4, 2, 1062)
    assert 0.0 <= float(sample["future_tactile"].min()) <= float(sample["tactile"].max()) <= 1.0


def test_stats_normalize_the_training_frames(tmp_path: Path) -> None:
    cfg = preset("htd", image_hw=(32, 32), horizon=4)
    eps = [
        load_episode(write_synthetic_episode(tmp_path / f"{i}.mcap", seed=i, seconds=1.0), cfg)
        for i in range(2)
    ]
    stats = episode_stats(eps)
    ds = ChunkDataset(eps, stats, cfg)
    x = torch.stack([ds[j]["proprio_body"] for j in range(len(ds))])
    varying = torch.tensor(stats["proprio_body"]["std"]) > 1e-3
    assert x.mean(0).abs().max() < 0.2  # every frame but the last of each episode
    assert (x.std(0)[varying] - 1).abs().max() < 0.2
    assert set(stats) == {"proprio_body", "proprio_hand", "hand_force", *cfg.action_dims}


def test_the_cache_decodes_each_file_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_synthetic_episode(tmp_path / "ep.mcap", seed=0, seconds=0.5)
    first = load_episode(path, CFG)
    monkeypatch.setattr(episodes_mod, "decode_episode", lambda *a, **k: pytest.fail("decoded"))
    again = load_episode(path, CFG)
    assert again.folder == first.folder and len(again) == len(first) == 16
    assert again.meta["metadata"]["episode"]["task"] == "synthetic"
    assert again.meta["reason"] == "done" and again.meta["task"] == "synthetic"
    # a file of one episode: that episode, in the folder it has always had
    (only,), errors = load_file_episodes(path, CFG)
    assert not errors and only.folder == first.folder and only.meta == first.meta
    assert only.folder.name.endswith(episodes_mod.cache_key(first.sha256, CFG, 30.0))
    assert "part" not in only.meta
    other = preset("htd_no_touch_td", cameras=("head_left",), image_hw=(40, 40), horizon=3)
    monkeypatch.undo()
    assert load_episode(path, other).folder != first.folder  # image size is in the key


def test_a_missing_stream_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path) as w:
        w.write(m.JOINTS, m.JointState(), 0)
    with pytest.raises(ValueError, match="no messages on"):
        load_episode(path, CFG)


def test_step_sampler_is_a_function_of_seed_and_step() -> None:
    a = StepSampler(50, 4, seed=1)
    resumed = StepSampler(50, 4, seed=1, start_step=7)
    it_a, it_r = iter(a), iter(resumed)
    first = [next(it_a) for _ in range(20)]
    assert [next(it_r) for _ in range(13)] == first[7:]
    r0, r1 = StepSampler(50, 4, 1, rank=0, world=2), StepSampler(50, 4, 1, rank=1, world=2)
    b0, b1 = r0.batch(0), r1.batch(0)
    assert not set(b0) & set(b1) and len(b0) == len(b1) == 4


def test_split_holds_out_whole_episodes(tmp_path: Path) -> None:
    eps = [episodes_mod.Episode(f"{i}", f"{i:064x}", tmp_path) for i in range(10)]
    train, val = split_episodes(eps, 0.2, seed=0)
    assert (
        len(val) == 2
        and len(train) == 8
        and not {e.source for e in train} & {e.source for e in val}
    )
    assert split_episodes(eps[:1], 0.2, seed=0) == (eps[:1], [])
    assert [e.source for e in val] == ["4", "6"]  # as before files held several episodes


def test_split_keeps_the_episodes_of_one_file_on_one_side(tmp_path: Path) -> None:
    """The episodes of a session file (near-identical neighbours) are all held out or all
    trained on: whole files, each that fits in what is left of round(val_fraction * n)."""

    def files(*sizes: int) -> list[episodes_mod.Episode]:
        return [episodes_mod.Episode(f"{i}", f"{i:064x}", tmp_path, {"part": k})
                for i, size in enumerate(sizes) for k in range(size)]  # fmt: skip

    for seed in range(5):
        train, val = split_episodes(files(4, 4, 4, 4, 4), 0.2, seed)
        assert len(val) == 4 and len(train) == 16
        assert not {e.sha256 for e in train} & {e.sha256 for e in val}
        assert [e.meta["part"] for e in val] == [0, 1, 2, 3]  # in file order
        # a file too big for the budget stays in training; the small ones fill it
        train, val = split_episodes(files(1, 1, 8, 1, 1), 0.2, seed)
        assert "2" not in {e.source for e in val} and len(val) == 2
    # no file fits: the smallest is held out; one file: nothing is
    train, val = split_episodes(files(6, 3, 6), 0.1, seed=0)
    assert {e.source for e in val} == {"1"} and len(train) == 12
    assert split_episodes(files(5), 0.2, seed=0)[1] == []


def _recorded(folder: Path, split: str, events: list[str], kill: str = "") -> Path:
    """The one file the recorder writes from `events` ("start", or a stop's reason) at
    2, 4, ... ms, with a command at 1, 3, 5, ... ms; `kill`: "flushed" or "unflushed", the
    file as a SIGKILL leaves it after or before its chunk in progress was written (readable,
    no closing records)."""
    rec = Recorder(RecorderConfig(out_dir=str(folder), split=split))  # type: ignore[arg-type]
    for k, what in enumerate(["", *events]):
        if what:
            ev = m.EpisodeEvent(event=int(what != "start"), task=b"insert_t", seed=7,
                                success=1, reason=what.encode())  # fmt: skip
            rec.feed(m.EPISODE.suffix, ev.encode(k, 2 * k * MS, 0), time.time_ns())
        data = m.BodyCommand().encode(k, (2 * k + 1) * MS, 0)
        rec.feed(m.CMD_BODY.suffix, data, time.time_ns())
    if kill:
        assert rec.file is not None
        if kill == "flushed":
            rec.file.flush()
        rec.file.abandon()
    else:
        rec.close()
    (path,) = folder.glob("*.mcap")
    return path


def _complete(path: Path) -> bool:
    meta = read_metadata(path)
    return is_complete(meta, episode_events(path) if judged_by_events(meta) else {})


def test_a_session_file_the_recorder_closed_is_kept_by_the_default_filter(
    tmp_path: Path,
) -> None:
    """`htd record --split none` stopped cleanly: complete, so `episodes = complete` keeps
    it; its episodes (each start and the stop after it) are judged by their events; here the
    first one (`episode_events`)."""
    path = _recorded(tmp_path / "a", "none", ["start", "done"])
    meta = read_metadata(path)
    ep = episodes_mod.Episode(str(path), "0" * 64, tmp_path, {"metadata": meta,
                                                            **episode_events(path)})  # fmt: skip
    assert meta["episode"]["complete"] == "true" and wanted(ep, "complete")
    assert _complete(path)
    assert _complete(_recorded(tmp_path / "b", "none", []))  # no episodes: a plain recording
    # begun mid-episode (its stop first), then stopped in the next: that one is cut short
    path = _recorded(tmp_path / "c", "none", ["done", "start"])
    assert read_metadata(path)["episode"]["complete"] == "true" and not _complete(path)
    events = episode_events(_recorded(tmp_path / "d", "none", ["done", "start", "fallen"]))
    assert (events["start_sim_ns"], events["stop_sim_ns"], events["reason"]) == (
        4 * MS, 6 * MS, "fallen")  # fmt: skip


def test_a_file_the_recorder_never_closed_is_judged_by_its_events(tmp_path: Path) -> None:
    """The one rule of training and `htd results` (`is_complete`), on files a killed
    recorder leaves (no `episode` record), and on files without any recorder metadata."""
    assert not _complete(_recorded(tmp_path / "a", "episode", ["start"], kill="flushed"))
    # opened at a start that never reached the disk: cut short, not "no episode"
    assert not _complete(_recorded(tmp_path / "b", "episode", ["start"], kill="unflushed"))
    assert _complete(_recorded(tmp_path / "c", "none", ["start", "done"], kill="flushed"))
    assert not _complete(_recorded(tmp_path / "d", "none", ["start"], kill="flushed"))

    def events_only(name: str, *reasons: str) -> Path:
        path = tmp_path / f"{name}.mcap"
        with EpisodeWriter(path) as w:
            for k, reason in enumerate(reasons):
                w.write(m.EPISODE, m.EpisodeEvent(event=int(reason != "start"), seed=3,
                                                  reason=reason.encode()), k * MS)  # fmt: skip
        return path

    got = {why: _complete(events_only(why, "start", why)) for why in
           ("done", "fallen", "timeout", "shutdown", "request", "fault")}  # fmt: skip
    # as the recorder marks them: only the sim's shutdown and a fault (a required service
    # gone, realtime) cut an episode short (an operator may end each demonstration with a
    # reset request)
    assert got == {"done": True, "fallen": True, "timeout": True, "shutdown": False,
                   "request": True, "fault": False}  # fmt: skip
    assert not _complete(events_only("cut", "start"))
    assert _complete(events_only("plain"))  # no episode events: not an episode recording


def _seeds(eps: list[episodes_mod.Episode]) -> list[int]:
    return [int(ep.meta["seed"]) for ep in eps]


def test_a_session_file_is_cut_into_its_episodes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One episode per start/stop window, each with its own frames and judged by its own
    stop; the complete ones pass the default filter."""
    path = session_file(tmp_path / "rec")
    assert json.loads(read_metadata(path)["recorder"]["config"])["split"] == "none"
    assert [(w.start // MS, w.stop, w.info["seed"]) for w in episode_windows(path)] == [
        (0, 300 * MS, 7), (400, None, 8), (600, 1000 * MS, 9)]  # fmt: skip
    assert episode_windows(path)[1].end == 600 * MS - 1  # ends just before the next start
    eps, errors = load_file_episodes(path, CFG)
    assert not errors and _seeds(eps) == [7, 8, 9]
    assert [ep.meta["part"] for ep in eps] == [0, 1, 2]
    # 30 Hz ticks in [0, 300], [400, 600) and [600, 1000] ms
    assert [len(ep) for ep in eps] == [10, 6, 13]
    assert (eps[1].arrays["t_ns"] // MS).tolist() == [400, 435, 470, 500, 535, 570]
    for ep in eps:  # each episode's frames only, none from another or from between them
        seed = ep.meta["seed"]
        assert ep.arrays["act_base"][:, 0].tolist() == [seed] * len(ep)
        assert ep.arrays["proprio_body"][:, 0].tolist() == [seed] * len(ep)
        assert ep.arrays["head_left"][:, 0, 0, 0].tolist() == [seed + 1] * len(ep)
    assert _seeds([ep for ep in eps if wanted(ep, "complete")]) == [7, 9]
    assert _seeds([ep for ep in eps if wanted(ep, "success")]) == [7]
    assert eps[0].meta["reason"] == "done" and eps[2].meta["reason"] == "request"
    # the cache: one folder per episode, read back without decoding, not mixed up
    assert len({ep.folder for ep in eps}) == 3
    monkeypatch.setattr(episodes_mod, "decode_episode", lambda *a, **k: pytest.fail("decoded"))
    again, _ = load_file_episodes(path, CFG)
    assert [ep.folder for ep in again] == [ep.folder for ep in eps]
    assert [ep.meta for ep in again] == [ep.meta for ep in eps]
    assert [ep.arrays["act_base"][0, 0] for ep in again] == [7, 8, 9]
    first = load_episode(path, CFG)  # the first episode alone
    assert first.folder == eps[0].folder and len(first) == 10


def test_episode_windows_follow_the_events_in_file_order(tmp_path: Path) -> None:
    """A stop before any start is no episode; a start with no stop ends just before the
    next start, cut short; a second stop is ignored; each window is judged by its stop."""
    path = tmp_path / "events.mcap"
    events = ["done", "start", "done", "fallen", "start", "start", "shutdown", "start"]
    with EpisodeWriter(path) as w:
        for k, what in enumerate(events):
            ev = m.EpisodeEvent(event=int(what != "start"), seed=k, reason=what.encode())
            w.write(m.EPISODE, ev, k * MS)
    windows = episode_windows(path)
    assert [w[:3] for w in windows] == [
        (1 * MS, 2 * MS, 2 * MS), (4 * MS, None, 5 * MS - 1), (5 * MS, 6 * MS, 6 * MS),
        (7 * MS, None, None)]  # fmt: skip
    assert [w.info["seed"] for w in windows] == [1, 4, 5, 7]
    assert windows[0].info["reason"] == "done" and isinstance(windows[0], Window)
    meta = read_metadata(path)
    assert [is_complete(meta, w.info) for w in windows] == [True, False, False, False]
    assert episode_events(path) == {**windows[0].info, "start_sim_ns": MS, "stop_sim_ns": 2 * MS}
    # a window that cannot be an episode (here: no streams at all) is reported, not raised
    eps, errors = load_file_episodes(path, CFG)
    assert eps == [] and len(errors) == 4
    assert str(errors[1]).startswith(f"episode 2 of 4: {path}: no messages on")
