"""`htd`: the one command-line entry point. Subcommands import what they need lazily."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from typing import Any

from common.config import ConfigError

EXIT_CONFIG = 2


def _bus_cfg(args: argparse.Namespace) -> Any:
    from common.bus import BusConfig
    from common.config import from_dict, parse_overrides

    data = parse_overrides(args.bus or [])
    if args.robot:
        data["robot"] = args.robot
    return from_dict(BusConfig, data, prefix="bus.")


def _add_bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, help="robot name in keys (default g1)")
    p.add_argument(
        "--bus",
        action="append",
        metavar="KEY=VALUE",
        help="bus setting, e.g. --bus rendezvous=tcp/127.0.0.1:7500 (repeatable)",
    )


def cmd_run(args: argparse.Namespace) -> int:
    from common.bus import ZenohBus
    from common.config import from_dict, load_toml, merge, parse_overrides
    from services.registry import service_class

    data: dict[str, Any] = {}
    kind = args.kind
    if args.profile:
        from common.supervisor import load_profile

        profile = load_profile(args.profile, resolve=service_class)
        name = args.name or args.kind
        specs = {s.name: s for s in profile.service}
        if name not in specs:
            raise ConfigError(
                f"profile {profile.name} has no service {name!r}; valid: {', '.join(specs)}"
            )
        kind = specs[name].kind
        data = profile.resolved(specs[name])
        args.name = name
    cls = service_class(kind)
    if args.config:
        data = merge(data, load_toml(args.config))
    if args.config_json:
        data = merge(data, json.loads(args.config_json))
    data = merge(data, parse_overrides(args.set or []))
    bus_over = parse_overrides(args.bus or [])
    if bus_over or args.robot:
        data = merge(data, {"bus": {**bus_over, **({"robot": args.robot} if args.robot else {})}})
    cfg = from_dict(cls.config_type, data)
    with ZenohBus(cfg.bus) as bus:
        return int(cls(cfg, bus, name=args.name).run(max_ticks=args.ticks))


def cmd_up(args: argparse.Namespace) -> int:
    from common.supervisor import Supervisor, load_profile
    from services.registry import service_class

    profile = load_profile(args.profile, overrides=args.set or [], resolve=service_class)
    return Supervisor(profile).up(duration=args.duration)


def cmd_list(args: argparse.Namespace) -> int:
    from htd import tools

    return tools.list_all(_bus_cfg(args) if args.alive else None)


def cmd_echo(args: argparse.Namespace) -> int:
    from htd import tools

    return tools.echo(_bus_cfg(args), args.key, args.count, args.duration, args.full)


def cmd_hz(args: argparse.Namespace) -> int:
    from htd import tools

    return tools.hz(_bus_cfg(args), args.keys, args.window, args.duration)


def cmd_ps(args: argparse.Namespace) -> int:
    from htd import tools

    return tools.ps(_bus_cfg(args), args.wait, args.json)


BENCHES = {
    "bus": "htd.bench_bus",
    "sim": "services.sim.bench",
    "ik": "services.ik.bench",
    "retarget": "services.retarget.bench",
    "lbc": "services.lbc.bench",
    "recorder": "services.recorder.bench",
    "train": "training.bench",
    "hotswap": "services.policy.bench",
}


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    if args.what not in BENCHES:
        raise ConfigError(f"bench: unknown benchmark {args.what!r}; valid: {', '.join(BENCHES)}")
    mod = importlib.import_module(BENCHES[args.what])
    rest = list(args.rest)
    if args.json and "--json" not in rest:
        rest.insert(0, "--json")
    return int(mod.main(rest) or 0)


def cmd_record(args: argparse.Namespace) -> int:
    from services.recorder.cli import record_main

    return record_main(
        _bus_cfg(args),
        args.out,
        include=args.include or ("**",),
        exclude=args.exclude or (),
        duration=args.duration,
        split=args.split,
        operator=args.operator,
    )


def cmd_collect(args: argparse.Namespace) -> int:
    from htd.collect import collect_main

    return collect_main(
        task=args.task,
        episodes=args.episodes,
        out=args.out,
        seed=args.seed,
        profile=args.profile,
        replay=args.replay,
        overrides=args.set or [],
        as_json=args.json,
    )


def cmd_view(args: argparse.Namespace) -> int:
    from services.viewer.cli import view_main

    return int(
        view_main(
            _bus_cfg(args),
            source=args.source,
            save=args.save,
            serve=args.serve,
            port=args.port,
            duration=args.duration,
            image_hz=args.image_hz,
        )
    )


def cmd_policy(args: argparse.Namespace) -> int:
    from services.policy.cli import policy_load_main

    return int(policy_load_main(_bus_cfg(args), args.path, timeout_s=args.timeout))


def cmd_eval(args: argparse.Namespace) -> int:
    from htd.collect import check_task
    from htd.eval import eval_main

    check_task(args.task)
    return int(
        eval_main(
            task=args.task,
            checkpoint=args.checkpoint,
            episodes=args.episodes,
            seeds=args.seeds,
            as_json=args.json,
            compare=args.compare,
            profile=args.profile,
            overrides=args.set or [],
            record=args.record,
            timeout_s=args.timeout,
        )
    )


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="htd", description="HTD runtime")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run one service in this process")
    p.add_argument("kind", help="service kind (see `htd list`), or with --profile its name")
    p.add_argument("--name", default=None, help="instance name (default: the kind)")
    p.add_argument(
        "--profile", default=None, help="take the config of this service from a launch profile"
    )
    p.add_argument("--config", default=None, help="TOML file with the service's config")
    p.add_argument("--config-json", default=None, help=argparse.SUPPRESS)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override")
    p.add_argument("--ticks", type=int, default=None, help="stop after N ticks")
    _add_bus_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("up", help="start a launch profile under the supervisor")
    p.add_argument("profile", help="profile name (htd/profiles/NAME.toml) or path")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="profile override")
    p.add_argument("--duration", type=float, default=None, help="stop after N seconds")
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("list", help="message types, topics and service kinds")
    p.add_argument("--alive", action="store_true", help="also ask which services are up")
    _add_bus_args(p)
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("echo", help="print decoded messages on a key")
    p.add_argument("key", help="key suffix under htd/<robot>/, e.g. state/joints; ** allowed")
    p.add_argument("-n", "--count", type=int, default=None)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--full", action="store_true", help="print whole arrays")
    _add_bus_args(p)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("hz", help="rate, jitter, age and dropped messages of keys")
    p.add_argument("keys", nargs="+", help="key suffixes, e.g. camera/head_left")
    p.add_argument("--window", type=float, default=1.0, help="report period [s]")
    p.add_argument("--duration", type=float, default=None)
    _add_bus_args(p)
    p.set_defaults(func=cmd_hz)

    p = sub.add_parser("ps", help="services alive, with rates and counters")
    p.add_argument("--wait", type=float, default=1.5, help="listen this long [s]")
    p.add_argument("--json", action="store_true")
    _add_bus_args(p)
    p.set_defaults(func=cmd_ps)

    p = sub.add_parser("bench", help="benchmarks: " + ", ".join(BENCHES))
    p.add_argument("what", help=", ".join(BENCHES))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the benchmark's own options")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("record", help="record the bus to MCAP (one file per episode)")
    p.add_argument("--out", default="recordings")
    p.add_argument("--include", action="append", help="key expression (repeatable)")
    p.add_argument("--exclude", action="append", help="key expression (repeatable)")
    p.add_argument("--split", default="episode", help="episode or none")
    p.add_argument("--operator", default="", help="who operated, stored in the files")
    p.add_argument("--duration", type=float, default=None)
    _add_bus_args(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("collect", help="collect episodes with a scripted operator (lockstep)")
    p.add_argument("--task", default="insert_t")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--out", default="recordings")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default="collect")
    p.add_argument("--replay", default=None, help="MCAP with an operator stream to replay")
    p.add_argument(
        "--set",
        action="append",
        metavar="SERVICE.KEY=VALUE",
        help="service config override, e.g. sim.width=96",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary at the end")
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("view", help="rerun viewer: live from the bus or from an MCAP file")
    p.add_argument("source", nargs="?", default=None, help="MCAP file (default: live)")
    p.add_argument("--save", default=None, help="write an .rrd file instead of a viewer")
    p.add_argument("--serve", action="store_true", help="serve the web viewer on loopback")
    p.add_argument("--port", type=int, default=9876, help="gRPC port (loopback)")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port (loopback)")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--image-hz", type=float, default=10.0)
    _add_bus_args(p)
    p.set_defaults(func=cmd_view)

    sub.add_parser("train", help="train a policy preset (see `htd train --help`)")
    sub.add_parser("results", help="collect, train every preset, evaluate, write the table")

    p = sub.add_parser("policy", help="talk to the running policy service")
    psub = p.add_subparsers(dest="policy_cmd", required=True)
    q = psub.add_parser("load", help="hot-swap to a checkpoint (exit 1 if refused)")
    q.add_argument("path")
    q.add_argument("--timeout", type=float, default=60.0)
    _add_bus_args(q)
    q.set_defaults(func=cmd_policy)

    p = sub.add_parser("eval", help="evaluate checkpoints over seeded episodes (lockstep)")
    p.add_argument("--task", default="insert_t")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--compare", nargs="+", metavar="CKPT", default=None)
    p.add_argument("--profile", default="eval")
    p.add_argument("--record", default=None, metavar="DIR")
    p.add_argument("--timeout", type=float, default=None)
    p.add_argument("--set", action="append", metavar="SERVICE.KEY=VALUE")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":  # its own parser (argparse REMAINDER drops leading --x)
        from training.cli import train_main

        return int(train_main(argv[1:]) or 0)
    if argv and argv[0] == "results":
        from htd.results import main as results_main

        return results_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    # headless rendering by default (before anything imports mujoco); a user's setting wins
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"htd: config error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
