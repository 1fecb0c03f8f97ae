"""`exo certs init DIR` / `exo certs show DIR`: the identities of mutual TLS (docs/security.md)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="local CA and one certificate per role, for `exo up --secure`")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    init = verbs.add_parser("init", help="a CA and, per role, a certificate, key, password (0600) in DIR")
    init.add_argument("dir", metavar="DIR")
    init.add_argument("--host", action="append", default=[], metavar="ADDR",
                      help="another address clients reach the router on (repeatable; localhost, 127.0.0.1 and"
                           " ::1 always)")
    init.add_argument("--days", type=int, default=365, help="validity (default 365)")
    init.add_argument("--force", action="store_true", help="replace an existing CA and every certificate")
    init.set_defaults(func=run_init)
    show = verbs.add_parser("show", help="every role's certificate, expiry and status; exit 1 if one is unusable")
    show.add_argument("dir", metavar="DIR")
    show.set_defaults(func=run_show)


def run_init(args: argparse.Namespace) -> int:

    from exo.boundary import UserError, output_dir
    from exo.certs import DEFAULT_HOSTS, init

    if args.days < 1:
        raise UserError("--days must be >= 1", args.days)
    directory = output_dir(args.dir, "certs folder")
    written = init(directory, [*DEFAULT_HOSTS, *args.host], args.days, args.force)
    print(f"{len(written)} files in {directory} (keys 0600); `exo certs show {directory}`;"
          f" turn it on with `exo --set security.dir={directory} up --secure`")  # --set is global: first
    return 0


def run_show(args: argparse.Namespace) -> int:
    from exo.boundary import input_dir
    from exo.certs import show

    directory = input_dir(args.dir, "certs folder")
    rows = show(directory)
    print(f"{'role':<11} {'expires':<18} {'days':>5}  status")
    for r in rows:
        print(f"{r['role']:<11} {r['expires']:<18} {r['days_left']:>5}  {r['status']}")
    return 0 if all(r["status"] == "ok" for r in rows) else 1
