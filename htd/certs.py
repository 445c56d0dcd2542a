"""`htd certs`: the secure bus profile's certificates (`bus.security = "mtls"`).

    htd certs init [--out DIR] [--names sim lbc ...]   # a CA and one certificate per name
    htd certs acl [--robot g1]                         # the access-control table, as JSON

`init` writes DIR/ca.pem (and its key ca.key), and NAME.pem + NAME.key for every name
(default: every service name of the profiles and `operator`, the command-line tools'
identity); an existing CA in DIR is reused, so names can be added later. DIR defaults to
$HTD_PKI, else ~/.config/htd/pki, where `bus.pki = ""` looks. Keys are written 0600.
Then run anything with `--bus security=mtls` (and `--bus pki=DIR` for another folder).
docs/reliability.md, "Secure bus", has the rules.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from common.robot import ROBOT
from common.security import IDENTITIES, access_control, default_pki, init_pki


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("init", "acl"))
    p.add_argument("--out", default=None, help="certificate folder (default: $HTD_PKI or "
                   "~/.config/htd/pki)")  # fmt: skip
    p.add_argument("--names", nargs="+", default=list(IDENTITIES), metavar="NAME",
                   help="identities (certificate common names) to make")  # fmt: skip
    p.add_argument("--days", type=int, default=365)
    p.add_argument("--robot", default=ROBOT, help="for acl: the robot key chunk")


def main(args: argparse.Namespace) -> int:
    if args.action == "acl":
        print(json.dumps(access_control(args.robot, tuple(args.names)), indent=1))
        return 0
    out = Path(args.out).expanduser() if args.out else default_pki()
    files = init_pki(out, tuple(args.names), args.days)
    print(f"{len(files)} files in {out}: CA {out / 'ca.pem'}, identities {' '.join(args.names)}")
    return 0
