"""The secure bus profile (bus.security = "mtls") across real processes: certificates from
`htd certs init`, TLS with client certificates, and access control by key owner."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.bus import BusConfig, ZenohBus
from common.config import ConfigError
from common.messages import CMD_BODY, POLICY_LOAD
from common.security import access_control, owned
from common.wire import text
from tests.conftest import ROOT, htd_cmd, wait_for

PUB = """
import sys, time
from common.bus import BusConfig, ZenohBus
from common.messages import CMD_BODY, POLICY_LOAD, BodyCommand, PolicyLoad
rdv, pki, ident, value = sys.argv[1:5]
cfg = BusConfig(rendezvous=rdv, security="none" if ident == "-" else "mtls", pki=pki,
                identity="" if ident == "-" else ident)
with ZenohBus(cfg) as bus:
    body, load = bus.publisher(CMD_BODY), bus.publisher(POLICY_LOAD)
    for i in range(3000):
        body.put(BodyCommand(height=float(value)), sim_ns=i)
        load.put(PolicyLoad(path=("ckpt-" + value).encode()), sim_ns=i)
        time.sleep(0.01)
"""


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki")
    r = subprocess.run(htd_cmd("certs", "init", "--out", str(out), "--names", "sim",
                               "teleop", "recorder", "operator"), cwd=ROOT,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


def test_certs_init_makes_a_ca_and_private_keys(pki: Path) -> None:
    names = {p.name for p in pki.iterdir()}
    assert {"ca.pem", "ca.key", "sim.pem", "sim.key", "operator.pem"} <= names
    assert all((pki / n).stat().st_mode & 0o077 == 0 for n in names if n.endswith(".key"))


def test_only_the_owners_of_a_key_reach_its_subscribers(procs: list, rendezvous: str,
                                                        pki: Path) -> None:  # fmt: skip
    """#20: under bus.security=mtls the sim receives cmd/body from teleop (its owner) but
    not from a process with the recorder's certificate, nor from one with no certificate
    (plain tcp); policy/load only from the operator's certificate, not teleop's."""
    cfg = BusConfig(rendezvous=rendezvous, security="mtls", pki=str(pki), identity="sim")
    with ZenohBus(cfg) as bus:
        body = bus.subscriber(CMD_BODY, mode="fifo", depth=4096)
        load = bus.subscriber(POLICY_LOAD, mode="fifo", depth=4096)
        for ident, value in (("teleop", "0.5"), ("recorder", "0.6"), ("-", "0.7"),
                             ("operator", "0.8")):  # fmt: skip
            args = [sys.executable, "-c", PUB, rendezvous, str(pki), ident, value]
            procs.append(subprocess.Popen(args, cwd=ROOT, stderr=subprocess.DEVNULL))
        heights: set[float] = set()
        paths: set[str] = set()

        def drain() -> bool:
            heights.update(float(m.height) for m in iter(body.try_recv, None))
            paths.update(text(m.path) for m in iter(load.try_recv, None))
            return 0.5 in heights and "ckpt-0.8" in paths

        assert wait_for(drain, timeout=60), (heights, paths)
        t_end = time.monotonic() + 3.0  # the others have had their chance to get through
        while time.monotonic() < t_end:
            drain()
            time.sleep(0.05)
    assert heights == {0.5}
    assert paths == {"ckpt-0.8"}


def test_secure_config_mistakes_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="bus.security"):
        BusConfig(security="tls")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="htd certs init"):
        ZenohBus(BusConfig(rendezvous="", security="mtls", pki=str(tmp_path), identity="sim"))
    with pytest.raises(ConfigError, match="tls needs certificates"):
        BusConfig(rendezvous="tls/127.0.0.1:7447")
    BusConfig(rendezvous="tls/127.0.0.1:7447", security="mtls")  # fine: TLS is on


def test_the_access_table_gives_each_key_its_owners() -> None:
    acl = access_control("g1")
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert "htd/g1/cmd/**" in rules["put-teleop"]["key_exprs"]
    assert "htd/g1/policy/load" not in rules["put-teleop"]["key_exprs"]
    assert "htd/g1/status/recorder" in rules["put-recorder"]["key_exprs"]
    assert rules["token-sim"]["key_exprs"] == ["htd/g1/svc/sim"]
    assert owned("lbc") == ["target/lower", "ack/lbc", "status/lbc"]
    json.dumps(acl)  # what zenoh's config takes
