"""`htd policy load` against a policy service on a real zenoh bus (realtime, in a thread of
this process; the observations come from the hot-swap bench's synthetic sim)."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import pytest
import torch

from common.bus import BusConfig, ZenohBus
from services.policy.bench import Sim
from services.policy.cli import policy_load_main, request_path
from services.policy.random_checkpoint import random_checkpoint
from services.policy.service import PolicyConfig, PolicyService
from tests.conftest import wait_for
from training.models import preset
from training.synthetic_episodes import tiny_model

torch.set_num_threads(1)


def test_policy_load_swaps_or_reports_the_refusal(
    tmp_path: Path, rendezvous: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = preset("htd_no_touch_td", **tiny_model())
    a = random_checkpoint(tmp_path / "a", cfg, seed=0, step=1)
    b = random_checkpoint(tmp_path / "b", cfg, seed=1, step=7)
    bad = tmp_path / "bad"
    shutil.copytree(a, bad)
    (bad / "config.json").write_text("{}")
    bus_cfg = BusConfig(rendezvous=rendezvous)
    with ZenohBus(bus_cfg) as bus, ZenohBus(bus_cfg) as sim_bus:
        sim = Sim(sim_bus, (48, 64))
        sim.start()
        svc = PolicyService(PolicyConfig(checkpoint=str(a), bus=bus_cfg), bus)
        thread = threading.Thread(target=svc.run, kwargs={"install_signals": False})
        thread.start()
        try:
            assert wait_for(lambda: svc.swaps == 1, timeout=30)
            assert policy_load_main(bus_cfg, str(bad), timeout_s=30) == 1
            assert "not an htd-model/1 checkpoint" in capsys.readouterr().err
            assert policy_load_main(bus_cfg, str(b), timeout_s=30) == 0
            assert "(step 7," in capsys.readouterr().out
            assert svc.policy is not None and svc.policy.path == str(b.resolve())
        finally:
            svc.stop()
            sim.stop.set()
            thread.join(timeout=10)
            sim.join(timeout=10)


def test_no_policy_service_is_an_error(rendezvous: str) -> None:
    assert policy_load_main(BusConfig(rendezvous=rendezvous), "/nowhere", timeout_s=0.5) == 1


def test_request_paths_are_absolute_when_they_exist_here(tmp_path: Path) -> None:
    assert request_path(str(tmp_path)) == str(tmp_path.absolute())
    assert request_path("/checkpoints/run/latest") == "/checkpoints/run/latest"
