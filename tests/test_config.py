"""Strict config loading and the CLI's exit code 2 on config mistakes."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from typing import Literal

import pytest

from common.bus import BusConfig
from common.config import ConfigError, from_dict, parse_overrides
from common.service import ServiceConfig
from tests.conftest import htd_cmd


@dataclass(frozen=True)
class Inner:
    gain: float = 1.0


@dataclass(frozen=True)
class Outer:
    mode: Literal["a", "b"] = "a"
    n: int = 1
    names: tuple[str, ...] = ()
    inner: Inner = field(default_factory=Inner)


def test_valid_config_builds() -> None:
    cfg = from_dict(Outer, {"mode": "b", "n": 3, "names": ["x"], "inner": {"gain": 2}})
    assert cfg == Outer("b", 3, ("x",), Inner(2.0))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"nn": 1}, r"unknown key nn; valid keys: inner, mode, n, names"),
        ({"inner": {"gian": 1}}, r"unknown key inner\.gian; valid keys: gain"),
        ({"mode": "c"}, r"mode: 'c' is not valid; valid: one of 'a', 'b'"),
        ({"n": "3"}, r"n: expected an integer"),
        ({"n": True}, r"n: expected an integer"),
        ({"inner": {"gain": "x"}}, r"inner\.gain: expected a number"),
        ({"names": "x"}, r"names: expected a list"),
    ],
)
def test_mistakes_name_the_key(data: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        from_dict(Outer, data)


def test_bus_endpoint_is_checked() -> None:
    with pytest.raises(ConfigError, match=r"bus\.connect: bad endpoint 'localhost:7447'"):
        from_dict(BusConfig, {"connect": ["localhost:7447"]})
    with pytest.raises(ConfigError, match="has no port"):
        BusConfig(rendezvous="tcp/127.0.0.1")


@pytest.mark.parametrize(
    ("endpoint", "needle"),
    [
        ("tcp/999.1.1.1:7447", "999.1.1.1 is not an IP address or host name"),
        ("tcp/127.0.0.1:notaport", "port 'notaport' is not a number in 0..65535"),
        ("tcp/127.0.0.1:70000", "port '70000' is not a number in 0..65535"),
        ("tcp/bad_host!:7447", "is not an IP address or host name"),
        ("tls/127.0.0.1:7447", "tls needs certificates"),
        ("quic/127.0.0.1:7447", "quic needs certificates"),
    ],
)
def test_endpoints_that_cannot_work_are_refused(endpoint: str, needle: str) -> None:
    """#20: these were accepted and the service ran cut off from everyone."""
    with pytest.raises(ConfigError, match="bus.connect") as e:
        BusConfig(connect=(endpoint,))
    assert needle in str(e.value)


@pytest.mark.parametrize(
    "endpoint", ["tcp/127.0.0.1:7447", "tcp/localhost:0", "tcp/[::1]:7447", "tcp/robot-1.lan:7447",
                 "udp/10.0.0.2:7447", "unixsock-stream//tmp/htd.sock"],
)  # fmt: skip
def test_good_endpoints_pass(endpoint: str) -> None:
    assert BusConfig(connect=(endpoint,)).connect == (endpoint,)


@pytest.mark.parametrize(
    "over",
    [{"rendezvous": "tcp/0.0.0.0:7447"}, {"listen": ["tcp/192.168.1.5:7450"]},
     {"rendezvous": "tcp/[::]:7447"}, {"listen": ["tcp/robot-1.lan:7450"]}],
)  # fmt: skip
def test_listening_beyond_this_machine_needs_listen_any(over: dict, caplog) -> None:  # type: ignore[no-untyped-def]
    """#20: `--bus rendezvous=tcp/0.0.0.0:...` silently listened on every interface."""
    with pytest.raises(ConfigError, match="listens beyond this machine .* bus.listen_any = true"):
        from_dict(BusConfig, over)
    with caplog.at_level("WARNING", logger="htd.bus"):
        cfg = from_dict(BusConfig, {**over, "listen_any": True})
    assert cfg.listen_any and "nothing authenticates peers" in caplog.text


def test_loopback_and_connecting_out_need_nothing() -> None:
    assert (
        BusConfig(rendezvous="tcp/localhost:7447", listen=("tcp/[::1]:7450",)).listen_any is False
    )
    BusConfig(connect=("tcp/10.0.0.2:7447",))  # connecting to a router elsewhere: fine
    BusConfig(mode="client", rendezvous="tcp/10.0.0.2:7447")  # a client does not listen


def test_a_rate_that_would_spin_is_refused() -> None:
    """#20: rate_hz=1e9 ran a busy loop."""
    with pytest.raises(ConfigError, match=r"rate_hz: 1e\+09 .* at most 1000"):
        from_dict(ServiceConfig, {"rate_hz": 1e9})
    assert from_dict(ServiceConfig, {"rate_hz": 1000.0, "clock": "realtime"}).rate_hz == 1000.0


def test_a_missing_replay_file_is_refused_before_anything_starts(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """#20: teleop crashed with a traceback, restarted 6 times and collect never exited."""
    r = subprocess.run(
        htd_cmd("collect", "--task", "insert_t", "--episodes", "1", "--out", str(tmp_path),
                "--replay", str(tmp_path / "nonexistent.mcap")),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr[-2000:]
    assert (
        "replay_file" in r.stderr and "nonexistent.mcap" in r.stderr and "no such file" in r.stderr
    )
    assert "Traceback" not in r.stderr


def test_service_config_checks() -> None:
    with pytest.raises(ConfigError, match="clock"):
        from_dict(ServiceConfig, {"clock": "wall"})
    with pytest.raises(ConfigError, match="rate_hz"):
        from_dict(ServiceConfig, {"rate_hz": -1})


def test_overrides_parse_toml_values() -> None:
    assert parse_overrides(["a.b=3", "c=true", "d=hello", "e=[1, 2]"]) == {
        "a": {"b": 3},
        "c": True,
        "d": "hello",
        "e": [1, 2],
    }
    with pytest.raises(ConfigError):
        parse_overrides(["novalue"])


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["run", "talker", "--set", "rate_hz=fast"], "rate_hz: expected a number"),
        (["run", "talker", "--set", "colour=red"], "unknown key colour"),
        (["run", "nosuch"], "unknown service 'nosuch'; valid:"),
        (["echo", "x", "--bus", 'connect=["bad"]'], "bus.connect: bad endpoint"),
        (["up", "nosuchprofile"], "no profile 'nosuchprofile'; valid: "),
    ],
)
def test_cli_config_errors_exit_2(args: list[str], needle: str) -> None:
    r = subprocess.run(htd_cmd(*args), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr


@dataclass(frozen=True)
class Fixed:
    pair: tuple[float, int] = (0.0, 0)
    rows: tuple[tuple[float, float], ...] = ()


def test_fixed_and_nested_tuples() -> None:
    cfg = from_dict(Fixed, {"pair": [1.5, 2], "rows": [[1, 2], [3.5, 4]]})
    assert cfg == Fixed((1.5, 2), ((1.0, 2.0), (3.5, 4.0)))
    with pytest.raises(ConfigError, match=r"pair\[1\]: expected an integer"):
        from_dict(Fixed, {"pair": [1.5, 2.5]})
