"""`htd policy load CKPT`: ask the running policy service to hot-swap to a checkpoint.

Sends a PolicyLoad request on `policy/load` and waits for the service's `policy/status`
to count the swap (exit 0) or the refusal (exit 1, with the reason). The path is read by
the policy service, on its host: a path that exists here is sent as an absolute path,
anything else as given (e.g. /checkpoints/run/latest inside the containers).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from common import messages as m
from common.bus import BusConfig, ZenohBus
from common.config import ConfigError
from common.wire import text


def request_path(path: str) -> str:
    p = Path(path).expanduser()
    out = str(p.absolute()) if p.exists() else path
    if len(out.encode()) > 256:
        raise ConfigError(f"checkpoint path: {len(out.encode())} bytes; PolicyLoad holds 256")
    return out


def policy_load_main(bus_cfg: BusConfig, path: str, timeout_s: float = 60.0) -> int:
    target = request_path(path)
    with ZenohBus(bus_cfg) as bus:
        status = bus.subscriber(m.POLICY_STATUS, mode="latest")
        load = bus.publisher(m.POLICY_LOAD)
        before = status.recv(timeout=min(3.0, timeout_s))  # the status comes at about 1 Hz
        if before is None:
            print("policy load: no policy service answers on policy/status", file=sys.stderr)
            return 1
        swaps, refused = int(before.swaps), int(before.refused)
        load.put(m.PolicyLoad(path=target.encode()), 0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = status.recv(timeout=0.2)
            if s is None:
                continue
            if int(s.swaps) > swaps:
                print(f"running {text(s.checkpoint)} (step {int(s.step)}, "
                      f"sha256 {text(s.sha256)[:16]})")  # fmt: skip
                return 0
            if int(s.refused) > refused:
                print(f"refused {target}: {text(s.reason)}; still running "
                      f"{text(s.checkpoint) or 'nothing'}", file=sys.stderr)  # fmt: skip
                return 1
    print(f"policy load: no answer in {timeout_s} s", file=sys.stderr)
    return 1
