"""The runtime container's Dockerfile passes hadolint; compose.yaml parses and wires the eval
and teleop profiles' services to one zenoh router, with the shared checkpoint volume."""

from __future__ import annotations

import yaml

from common.supervisor import load_profile
from services.registry import service_class
from tests.conftest import ROOT, hadolint

DOCKERFILE = ROOT / "docker" / "runtime.Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"
BUS = ["--bus", "mode=client", "--bus", 'connect=["tcp/router:7447"]', "--bus", "rendezvous="]


def test_runtime_dockerfile_lints_clean() -> None:
    hadolint(DOCKERFILE)


def test_runtime_dockerfile_runs_htd_as_a_user_with_egl() -> None:
    text = DOCKERFILE.read_text()
    assert 'ENTRYPOINT ["htd"]' in text and "USER 1000:1000" in text
    assert "MUJOCO_GL=egl" in text and "libegl1" in text
    for folder in ("common", "services", "training", "htd"):
        assert f"COPY {folder} ./{folder}" in text


def test_compose_runs_each_profile_service_on_the_router() -> None:
    spec = yaml.safe_load(COMPOSE.read_text())
    services = spec["services"]
    assert services["router"]["image"].startswith("eclipse/zenoh")
    assert services["router"]["ports"] == ["${HTD_ROUTER_BIND:-127.0.0.1}:7447:7447/tcp"]
    for compose_profile, profile in (("eval", "eval"), ("teleop", "collect")):
        expected = {s.name for s in load_profile(profile, resolve=service_class).service}
        active = {
            n
            for n, s in services.items()
            if n != "router" and compose_profile in s.get("profiles", [compose_profile])
        }
        assert active == expected, profile
    for name, s in services.items():
        if name == "router":
            continue
        cmd = s["command"]
        assert cmd[:2] == ["run", name] and cmd[-len(BUS) :] == BUS, name
        assert "checkpoints:/checkpoints:ro" in s["volumes"]
        assert s["build"]["dockerfile"] == "docker/runtime.Dockerfile"
    assert services["policy"]["profiles"] == ["eval"]
    assert any(c.startswith("checkpoint=") for c in services["policy"]["command"])
    assert set(spec["volumes"]) == {"checkpoints", "recordings"}
