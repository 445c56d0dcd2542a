"""`htd` itself: options defined once in their modules, --bus everywhere the bus opens,
--version, one-line exit-2 mistakes, silence on echo/hz, one benchmark shape."""

from __future__ import annotations

import ast
import importlib.util
import json
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest

from common.bus import BusConfig, ZenohBus
from common.cli import format_result, print_result
from common.messages import BodyCommand
from htd.cli import BENCHES, main, parse_args
from htd.collect import build_profile
from htd.tools import KeyStats, hz_line
from tests.conftest import ROOT, htd_cmd, wait_for


def _htd(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(htd_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)  # fmt: skip


def test_version_is_the_package_version() -> None:
    from importlib.metadata import version

    r = _htd("--version")
    assert r.returncode == 0 and r.stdout.strip() == f"htd {version('htd-runtime')}"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("train", "--data", "/nonexistent", "--out", "o"), "--data /nonexistent: no such"),
        (("train", "export-lerobot", "--data", "/nonexistent", "--out", "o"), "no such"),
        (("eval", "--checkpoint", "/nonexistent", "--episodes", "1"), "checkpoint /nonexistent"),
        (("up", "demo", "--bus", "nope=1"), "unknown key bus.nope"),
        (("collect", "--set", "nope.x=1"), "no service 'nope'"),
    ],
)
def test_a_user_mistake_is_one_line_and_exit_2(args: tuple[str, ...], message: str) -> None:
    r = _htd(*args, timeout=30)  # eval refuses before it starts anything
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr


def test_train_help_shows_its_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse_args(["train", "--help"])
    out = capsys.readouterr().out
    assert "synth" in out and "export-lerobot" in out and "lbc" in out


@pytest.mark.parametrize("cmd", [("echo", "demo/nobody"), ("hz", "demo/nobody")])
def test_echo_and_hz_say_when_nothing_is_published(cmd: tuple[str, ...], rendezvous: str) -> None:
    r = _htd(*cmd, "--timeout", "1", "--bus", f"rendezvous={rendezvous}", timeout=30)
    assert r.returncode == 1
    assert "nothing published on htd/g1/demo/nobody in 1 s" in r.stderr
    assert "nan" not in r.stdout


def test_hz_never_prints_nan() -> None:
    ks = KeyStats()
    line = hz_line("k", ks.report(1.0))  # nothing in the window
    ks.add(0.0, BodyCommand(height=0.7).encode())  # one arrival: no jitter yet
    assert "nan" not in line and "nan" not in hz_line("k", ks.report(1.0))


def test_view_and_record_take_every_option_of_their_module(monkeypatch: Any) -> None:
    import services.recorder.cli as rec_cli
    import services.viewer.cli as view_cli

    seen: dict[str, Any] = {}
    monkeypatch.setattr(view_cli, "view_main", lambda *a, **kw: seen.update(view=(a, kw)) or 0)
    monkeypatch.setattr(rec_cli, "record_main", lambda *a, **kw: seen.update(rec=(a, kw)) or 0)
    bus = ["--bus", "rendezvous=tcp/127.0.0.1:7999"]
    assert main(["view", "--serve", "--web-port", "9191", *bus]) == 0
    (bus_cfg, *_), kw = seen["view"]
    assert kw["web_port"] == 9191 and bus_cfg.rendezvous == "tcp/127.0.0.1:7999"
    assert main(["record", "--profile", "collect", "--compression", "lz4", "--no-foxglove"]) == 0
    _, kw = seen["rec"]
    assert kw["profile"] == "collect" and kw["compression"] == "lz4"
    assert kw["foxglove_images"] is False and kw["foxglove_state"] is False


def test_collect_bus_reaches_every_service() -> None:
    rdv = "tcp/127.0.0.1:7999"
    prof = build_profile("collect", "insert_t", 0, "out", None, [f"bus.rendezvous={rdv}"], 1)
    assert prof.bus.rendezvous == rdv
    assert {prof.resolved(s)["bus"]["rendezvous"] for s in prof.service} == {rdv}


def test_up_on_a_free_port_via_bus(rendezvous: str, procs: list[subprocess.Popen[bytes]]) -> None:
    sup = subprocess.Popen(htd_cmd("up", "demo", "--bus", f"rendezvous={rendezvous}",
                                   "--duration", "30"), cwd=ROOT)  # fmt: skip
    procs.append(sup)
    with ZenohBus(BusConfig(rendezvous=rendezvous)) as bus:
        alive = wait_for(lambda: {"talker", "listener"} <= bus.alive(timeout=0.3), timeout=40)
    # a clean stop: a SIGKILLed supervisor once left a talker behind that had its SIGTERM
    # (PDEATHSIG) while still starting up
    sup.send_signal(signal.SIGINT)
    assert sup.wait(timeout=30) == 0
    assert alive, "the profile's services did not come up on the --bus rendezvous"


def test_every_benchmark_has_the_one_shape() -> None:
    """add_args(parser) and bench(args) -> dict in every module `htd bench` names (read,
    not imported: importing them all would load torch, mujoco and rerun)."""
    for name, module in BENCHES.items():
        spec = importlib.util.find_spec(module)
        assert spec is not None and spec.origin is not None, name
        tree = ast.parse(Path(spec.origin).read_text())
        funcs = {f.name: f for f in tree.body if isinstance(f, ast.FunctionDef)}
        assert {"add_args", "bench"} <= set(funcs), name
        ret = funcs["bench"].returns
        assert ret is not None and ast.unparse(ret).startswith("dict"), name


def test_the_shared_printer(capsys: pytest.CaptureFixture[str]) -> None:
    result = {"rate_hz": 10.0, "rows": [{"size": 64, "p50": 1.5}, {"size": 8496, "p50": 2.0}]}
    print_result(result, as_json=True)
    assert json.loads(capsys.readouterr().out) == result
    table = format_result(result).splitlines()
    assert table[0] == "rate_hz: 10.0" and table[1] == "   rows:"
    assert table[2].split() == ["size", "p50"] and table[4].split() == ["8496", "2.0"]


def test_results_passes_its_bus_on_to_collect_and_eval() -> None:
    from htd.results import bus_args

    args = parse_args(["results", "--out", "o", "--robot", "r2", "--bus", "rendezvous=tcp/h:1"])
    assert bus_args(args) == ["--robot", "r2", "--bus", "rendezvous=tcp/h:1"]
