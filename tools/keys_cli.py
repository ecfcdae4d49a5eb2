"""``triscan-keys``: the fleet's certificate authority and its identities (``docs/security.md``).

::

    triscan-keys init [--fleet NAME] [--dir DIR]           a new fleet CA in DIR
    triscan-keys issue ROBOT [--dir DIR]                   a robot's folder DIR/ROBOT (CN = robot id)
    triscan-keys issue-base NAME --host HOST [--host ...]  a base station's, valid for those hosts
    triscan-keys issue-viewer NAME                         read-only: fusion/obstacles, status, cloud
    triscan-keys issue-operator NAME                       a viewer that may also command robots and export
    triscan-keys list [--json]                             every identity, its expiry, revoked or not
    triscan-keys revoke ID                                 off the rosters (see docs/security.md)

``DIR`` defaults to ``$TRISCAN_CA``, else ``~/.config/triscan/ca``. Private keys are written
0600 and never printed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import sys
from pathlib import Path

from triscan.protocol.cli import add_log_level, examples
from triscan.protocol.errors import TriscanError
from triscan.protocol.pki import CA_DAYS, IDENTITY_DAYS, WARN_DAYS, FleetCA, Role


def default_ca_dir() -> Path:
    """``$TRISCAN_CA``, else ``$XDG_CONFIG_HOME/triscan/ca`` (``~/.config/triscan/ca``)."""
    env = os.environ.get("TRISCAN_CA")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config") / "triscan" / "ca"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="triscan-keys", description="The fleet's certificate authority: identities "
                                "for robots, base stations, viewers and operators (mutual TLS over Zenoh).")
    sub = p.add_subparsers(dest="command", required=True)

    examples_of = {"init": "triscan-keys init --fleet lab", "issue": "triscan-keys issue r1",
                   "issue-base": "triscan-keys issue-base base --host 192.168.1.10",
                   "issue-viewer": "triscan-keys issue-viewer laptop",
                   "issue-operator": "triscan-keys issue-operator ops",
                   "list": "triscan-keys list --json", "revoke": "triscan-keys revoke r7"}

    def cmd(name: str, help_: str) -> argparse.ArgumentParser:
        c = examples(sub.add_parser(name, help=help_, description=help_), examples_of[name])
        c.add_argument("--dir", type=Path, default=None, help="the CA folder (default: $TRISCAN_CA, else "
                       "~/.config/triscan/ca)")
        add_log_level(c, "WARNING")
        return c

    c = cmd("init", "make a new fleet CA")
    c.add_argument("--fleet", default="default", help="fleet name (default: 'default')")
    c.add_argument("--days", type=int, default=CA_DAYS, help=f"CA validity in days (default {CA_DAYS})")
    for name, role in (("issue", "robot"), ("issue-base", "base"), ("issue-viewer", "viewer"),
                       ("issue-operator", "operator")):
        c = cmd(name, f"issue (or renew) a {role}'s certificate into DIR/NAME/")
        c.add_argument("name", metavar="ROBOT" if role == "robot" else "NAME",
                       help="the robot id" if role == "robot" else f"the {role}'s name")
        c.add_argument("--days", type=int, default=IDENTITY_DAYS, help=f"validity in days (default {IDENTITY_DAYS})")
        if role == "base":
            c.add_argument("--host", action="append", required=True, default=[],
                           help="a host name or IP the base station is reached at (repeatable; the first is "
                           "where its router listens)")
        c.set_defaults(role=role)
    c = cmd("list", "list the identities issued")
    c.add_argument("--json", action="store_true")
    c = cmd("revoke", "revoke an identity")
    c.add_argument("name", metavar="ID")
    return examples(p, "triscan-keys init --fleet lab", "triscan-keys issue r1",
                    "triscan-keys issue-base base --host 192.168.1.10")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-keys``; 0 on success, 2 on bad input (the message says what)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s keys %(levelname)s %(name)s: %(message)s")
    directory = args.dir or default_ca_dir()
    try:
        if args.command == "init":
            ca = FleetCA.init(directory, args.fleet, args.days)
            print(f"fleet {ca.fleet}: CA in {directory} (ca.pem; ca-key.pem 0600: keep this folder off the robots), "
                  f"valid until {ca.ca_cert.not_valid_after_utc:%Y-%m-%d}")
            return 0
        ca = FleetCA.open(directory)
        if args.command == "list":
            return _list(ca, args.json)
        if args.command == "revoke":
            rec = ca.revoke(args.name)
            print(f"revoked {rec.role} {rec.name} ({rec.revoked}); rosters updated: running services refuse its "
                  f"messages at once, and their routers deny it everything after a restart (docs/security.md)")
            return 0
        role: Role = args.role
        hosts = tuple(getattr(args, "host", ()))
        renewed = args.name in ca.records
        folder = ca.issue(args.name, role, hosts, args.days)
        rec = ca.records[args.name]
        print(f"{'renewed' if renewed else 'issued'} {role} {args.name}: {folder} (cert.pem, key.pem 0600, ca.pem), "
              f"valid until {rec.not_after[:10]}" + (f", for {', '.join(hosts)}" if hosts else ""))
        if role == "base":
            print(f"roster: {folder / 'roster.json'}; start it with: triscan-fusion --keys {folder}")
        return 0
    except (TriscanError, ValueError, OSError) as exc:
        print(f"triscan-keys: {exc}", file=sys.stderr)
        return 2


def _list(ca: FleetCA, as_json: bool) -> int:
    now = dt.datetime.now(dt.UTC)
    rows = []
    for rec in sorted(ca.records.values(), key=lambda r: (r.role, r.name)):
        left = (dt.datetime.fromisoformat(rec.not_after) - now).total_seconds() / 86400
        state = "revoked" if rec.revoked else "expired" if left < 0 else "expires soon" if left < WARN_DAYS else "valid"
        rows.append({"name": rec.name, "role": rec.role, "not_after": rec.not_after, "days_left": round(left, 1),
                     "state": state, "revoked": rec.revoked, "hosts": list(rec.hosts), "serial": rec.serial})
    if as_json:
        print(json.dumps({"fleet": ca.fleet, "ca_not_after": ca.ca_cert.not_valid_after_utc.isoformat(),
                          "identities": rows}, indent=2))
        return 0
    print(f"fleet {ca.fleet}: CA valid until {ca.ca_cert.not_valid_after_utc:%Y-%m-%d}")
    print(f"{'name':<16} {'role':<9} {'expires':<11} {'days':>6}  {'state':<13} hosts")
    for r in rows:
        print(f"{r['name']:<16} {r['role']:<9} {r['not_after'][:10]:<11} {r['days_left']:>6.0f}  {r['state']:<13} "
              f"{','.join(r['hosts'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
