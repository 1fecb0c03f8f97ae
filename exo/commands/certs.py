"""`exo certs init|enable|show DIR`: the identities of mutual TLS, and security as the site setting
(docs/security.md)."""

from __future__ import annotations

import argparse

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "`show`: a role's certificate is unusable",
               2: "`enable`: the site config already sets [security] otherwise"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="local CA and one certificate per role; security on for the site"
                                      " (docs/security.md)")
    verbs = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    init = verbs.add_parser("init", help="a CA and, per role, a certificate, key, password (0600) in DIR")
    init.add_argument("dir", metavar="DIR")
    init.add_argument("--host", action="append", default=[], metavar="ADDR",
                      help="another address clients reach the router on (repeatable; localhost, 127.0.0.1 and"
                           " ::1 always)")
    init.add_argument("--days", type=int, default=365, help="validity (default 365)")
    init.add_argument("--force", action="store_true", help="replace an existing CA and every certificate")
    init.set_defaults(func=run_init)
    enable = verbs.add_parser("enable", help="make security the site setting every exo command reads"
                                              " ([security] in the site config: $EXO_CONFIG, ./exo.toml or"
                                              " ~/.config/exo-hlc/exo.toml)")
    enable.add_argument("dir", metavar="DIR")
    enable.set_defaults(func=run_enable)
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
          f" turn it on for every exo command with `exo certs enable {directory}`")
    return 0


def run_enable(args: argparse.Namespace) -> int:
    from exo.boundary import input_dir
    from exo.certs import enable
    from shared.config import site_file, user_config_path

    directory = input_dir(args.dir, "certs folder").absolute()
    site = site_file(args.config) or user_config_path()
    changed = enable(directory, site)
    print(f"security {'on' if changed else 'already on'} in {site} (dir {directory}): every exo command"
          " reading it connects with its role's certificate; start the loop with `exo up --sim`")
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
