"""Service kinds by name, imported lazily so that `htd echo` never imports mujoco or torch."""

from __future__ import annotations

import importlib
from typing import Any

from common.config import ConfigError

#: kind -> "module:Class"
SERVICES: dict[str, str] = {
    "talker": "services.demo.service:Talker",
    "listener": "services.demo.service:Listener",
}


def service_class(kind: str) -> Any:
    try:
        path = SERVICES[kind]
    except KeyError:
        valid = ", ".join(sorted(SERVICES))
        raise ConfigError(f"unknown service {kind!r}; valid: {valid}") from None
    module, _, cls = path.partition(":")
    return getattr(importlib.import_module(module), cls)
