"""The argparse pieces that `htd` subcommands in every layer share: the bus options
(`--robot`, `--bus KEY=VALUE`) and the one printer of a benchmark's result.

A subcommand's module defines its own options once (`add_args(parser)`) and runs from the
parsed namespace (`main(args)`; a benchmark: `bench(args)`, returning a dict); `htd/cli.py`
only routes to them. Nothing here imports more than the standard library until called.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from typing import Any


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """`--robot NAME` and `--bus KEY=VALUE` (repeatable): the BusConfig of the command."""
    p.add_argument("--robot", default=None, help="robot name in keys (default g1)")
    p.add_argument(
        "--bus",
        action="append",
        metavar="KEY=VALUE",
        help="bus setting, e.g. --bus rendezvous=tcp/127.0.0.1:7500 (repeatable)",
    )


def bus_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The `--bus` and `--robot` settings as a BusConfig dict (only what was given)."""
    from common.config import parse_overrides

    data = parse_overrides(getattr(args, "bus", None) or [])
    if getattr(args, "robot", None):
        data["robot"] = args.robot
    return data


def bus_config(args: argparse.Namespace) -> Any:
    """The BusConfig of `add_bus_args`' options; an unknown key raises ConfigError."""
    from common.bus import BusConfig
    from common.config import from_dict

    return from_dict(BusConfig, bus_settings(args), prefix="bus.")


def bus_overrides(args: argparse.Namespace) -> list[str]:
    """The same settings as launch-profile overrides (`bus.KEY=VALUE`), for `htd up`,
    `htd collect` and `htd eval`: every service of the profile gets the profile's bus."""
    out = [f"bus.{item}" for item in getattr(args, "bus", None) or []]
    if getattr(args, "robot", None):
        out.append(f"bus.robot={args.robot}")
    return out


def print_result(result: Mapping[str, Any], as_json: bool = False) -> None:
    """A benchmark's result: one JSON object (`as_json`), or a table of `key: value` lines
    where a list of rows (dicts) is printed as a table of its own."""
    print(json.dumps(result) if as_json else format_result(result), flush=True)


def format_result(result: Mapping[str, Any]) -> str:
    width = max((len(k) for k in result), default=0)
    lines: list[str] = []
    for key, value in result.items():
        if _is_rows(value):
            lines.append(f"{key:>{width}}:")
            lines += ["  " + line for line in _rows(value)]
        else:
            lines.append(f"{key:>{width}}: {value}")
    return "\n".join(lines)


def _is_rows(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _rows(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    cells = [cols] + [[str(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    return ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
