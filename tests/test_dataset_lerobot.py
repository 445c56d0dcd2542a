"""Export to the LeRobot v3 layout (skipped without pyarrow)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from htd.cli import main as htd_main
from tests.helpers import SESSION, dataset_cfg, session_file
from training.episodes import load_episode, load_file_episodes
from training.lerobot_export import DATA_FILE, EPISODES_FILE, export_lerobot
from training.models import preset
from training.synthetic_episodes import write_synthetic_dataset

CFG = dataset_cfg()

pq = pytest.importorskip("pyarrow.parquet")


def test_export_lerobot_v3(tmp_path: Path) -> None:
    data = tmp_path / "episodes"
    files = write_synthetic_dataset(data, episodes=2, seconds=1.0, camera_hw=(36, 48))
    out = tmp_path / "lerobot"
    argv = ["train", "export-lerobot", "--data", str(data), "--out", str(out), "--set",
            "model.image_hw=[32,40]"]  # fmt: skip
    assert htd_main(argv) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30.0
    assert info["total_episodes"] == 2 and info["total_frames"] == 62
    assert info["features"]["observation.tactile"]["shape"] == [2124]
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert len(table["index"]) == 62 and table["index"] == list(range(62))
    ep = load_episode(files[0], preset("htd", image_hw=(32, 40)))
    # action at frame t = the command of frame t + 1 (our chunk's first step)
    act = np.asarray(table["action"][:31], dtype=np.float32)
    assert np.array_equal(act[0, 18:22], ep.arrays["act_torso"][1])
    assert np.array_equal(act[-1, 18:22], ep.arrays["act_torso"][-1])
    png = table["observation.images.head_left"][3]["bytes"]
    img = np.asarray(Image.open(io.BytesIO(png))).transpose(2, 0, 1)
    assert np.array_equal(img, ep.arrays["head_left"][3])
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    rows = episodes.to_pylist()
    assert [r["dataset_from_index"] for r in rows] == [0, 31] and rows[1]["length"] == 31
    assert pq.read_table(out / "meta" / "tasks.parquet").to_pylist() == [
        {"task_index": 0, "task": "synthetic"}
    ]


def test_every_episode_of_a_session_file_is_exported(tmp_path: Path) -> None:
    """A session file (split = "none") is one LeRobot episode per start/stop window, each
    with its own frames, in file order, after the episodes of the files before it."""
    single = write_synthetic_dataset(tmp_path / "rec", episodes=1, seconds=0.5,
                                     camera_hw=(32, 32))  # fmt: skip
    session = session_file(tmp_path / "rec")
    info = export_lerobot([*single, session], tmp_path / "lerobot", CFG)
    eps, _ = load_file_episodes(session, CFG)
    lengths = [16, *(len(ep) for ep in eps)]
    assert info["total_episodes"] == 4 and info["total_frames"] == sum(lengths)
    rows = pq.read_table(tmp_path / "lerobot" / EPISODES_FILE).to_pylist()
    assert [r["length"] for r in rows] == lengths
    assert [(r["source"], r["part"]) for r in rows] == [
        (str(single[0]), 0), *((str(session), k) for k in range(3))]  # fmt: skip
    table = pq.read_table(tmp_path / "lerobot" / DATA_FILE).to_pydict()
    assert table["episode_index"] == [e for e, n in enumerate(lengths) for _ in range(n)]
    # each episode's own frames: observation.state[0] is the seed of the episode it is in
    state = np.asarray(table["observation.state"])[:, 0]
    first = [r["dataset_from_index"] for r in rows[1:]]
    assert state[first].tolist() == [seed for seed, *_ in SESSION]
    assert {r["tasks"][0] for r in rows[1:]} == {"insert_t"}
