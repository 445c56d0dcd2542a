"""`htd view` end to end: live from a real bus, and the rerun server it owns."""

import subprocess
import threading
import time
from pathlib import Path

import psutil
import pytest
import rerun as rr

from common.bus import BusConfig
from common.config import ConfigError
from services.viewer.cli import start_sinks, view_main
from services.viewer.process import RerunProcess
from tests.conftest import htd_cmd, wait_for


def _entities(path: Path) -> set[str]:
    return {c.entity_path for c in rr.chunk.RrdReader(path).stream()}


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # live saves go without
def test_live_from_a_real_bus_writes_an_rrd(
    tmp_path: Path, rendezvous: str, procs: list[subprocess.Popen[bytes]]
) -> None:
    bus = ["--bus", f"rendezvous={rendezvous}"]
    cmd = htd_cmd("synthetic", "--duration", "8", *bus)
    pub = subprocess.Popen(cmd, stdout=subprocess.PIPE)
    procs.append(pub)
    assert pub.stdout is not None and pub.stdout.readline().strip() == b"publishing"
    out = tmp_path / "live.rrd"
    rc = view_main(BusConfig(rendezvous=rendezvous), None, save=str(out), duration=3.0, robot=False)
    assert rc == 0
    assert out.stat().st_size > 20_000
    ents = _entities(out)
    expected = {
        "/camera/head_left",
        "/camera/wrist_right",
        "/tactile/left",
        "/plots/height/cmd",
        "/plots/hand_force/left",
        "/plots/joints/upper/measured",
    }
    assert expected <= ents, expected - ents


def _listening(pid: int) -> set[tuple[str, int]]:
    conns = psutil.Process(pid).net_connections(kind="tcp")
    return {(c.laddr.ip, c.laddr.port) for c in conns if c.status == psutil.CONN_LISTEN}


def test_serve_binds_loopback_and_the_server_ends_with_the_viewer() -> None:
    children: list[RerunProcess] = []
    try:
        sinks = start_sinks(children, None, True, False, "127.0.0.1", 0, 0, "1GB", "64MiB")
        assert len(sinks) == 1 and len(children) == 1
        server = children[0]

        # gRPC and the web viewer (the web port can open a moment after the gRPC one)
        def both() -> set[tuple[str, int]] | None:
            ls = _listening(server.pid)
            return ls if len(ls) >= 2 else None

        listen = wait_for(both, timeout=20)
        assert listen, _listening(server.pid)
        assert server.grpc_port in {port for _, port in listen}
        assert {ip for ip, _ in listen} == {"127.0.0.1"}, listen
    finally:
        for c in children:
            c.stop()
    assert not psutil.pid_exists(server.pid) or psutil.Process(server.pid).status() == "zombie"


def test_a_serving_replay_leaves_no_process_behind(tmp_path: Path) -> None:
    from tests.helpers import write_mcap

    src = tmp_path / "ep.mcap"
    write_mcap(src, ticks=100)
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    seen: set[int] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            seen.update(p.pid for p in psutil.Process().children(recursive=True))
            time.sleep(0.05)

    t = threading.Thread(target=watch)
    t.start()
    try:
        rc = view_main(BusConfig(), str(src), serve=True, port=0, duration=1.5, robot=False,
                       web_port=0)  # fmt: skip
    finally:
        done.set()
        t.join()
    assert rc == 0
    started = seen - before
    assert started, "the viewer started no rerun server"
    after = {p.pid for p in psutil.Process().children(recursive=True)}
    assert not (started & after), "a rerun process outlived the viewer"


def test_no_display_and_no_sink_is_a_config_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ConfigError, match="--save"):
        view_main(BusConfig(), None)
    with pytest.raises(ConfigError, match="no such MCAP"):
        view_main(BusConfig(), "/nonexistent.mcap", save="x.rrd")
