"""`exo systemd install|uninstall|check|print`: the deployment under systemd (exo/systemd.py, docs/deploy.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "`install`/`uninstall` failed, or `check` found a FAIL"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("systemd", help="install, check or remove the systemd deployment of every process")
    p.add_argument("action", choices=("install", "uninstall", "check", "print"))
    p.add_argument("--prefix", type=Path, default=Path("/"), help="root to install under (default /)")
    p.add_argument("--reuse-env", action="store_true",
                   help="install: the venv takes its dependencies from this environment (tests, development)")
    p.add_argument("--user", action="store_true",
                   help="user units of this environment (~/.config/systemd/user, development), no install")
    p.add_argument("--config-path", type=Path, default=None,
                   help="--user: config the units point EXO_CONFIG at; check: config to check (default: the install's)")
    p.add_argument("--no-reload", action="store_true", help="do not run systemctl daemon-reload")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from exo import systemd
    from exo.cli import config_from_args

    if args.action == "check":
        return _check(args)
    cfg = config_from_args(args)
    try:
        if args.user:
            return _user(args, cfg)
        if args.action == "print":
            layout = systemd.Layout(args.prefix.absolute())
            for name, text in systemd.render_units(cfg, systemd.system_paths(layout)).items():
                print(f"# ---- {layout.units / name}\n{text}")
            for path, text in systemd.render_system_files(layout).items():
                print(f"# ---- {path}\n{text}")
            return 0
        if args.action == "install":
            from exo.boundary import output_dir

            output_dir(args.prefix, "--prefix")
            layout = systemd.install(cfg, args.prefix, reuse_env=args.reuse_env, reload=not args.no_reload)
            print(f"installed under {layout.prefix} (manifest {layout.manifest})")
            _next_steps(layout)
        else:
            for p in systemd.uninstall(args.prefix, reload=not args.no_reload):
                print(f"removed {p}")
    except systemd.InstallError as exc:
        print(f"exo systemd: {exc}", file=sys.stderr)
        return 1
    return 0


def _next_steps(layout) -> None:
    if layout.is_root_fs:
        print(f"next: set the keys marked SET in {layout.config}, then `exo systemd check`,"
              " then `systemctl enable --now exo.target` (docs/deploy.md)")
    else:
        print(f"a tree under {layout.prefix}, not this system's: systemd does not see it"
              f" (`exo systemd check --prefix {layout.prefix}` inspects it)")


def _user(args: argparse.Namespace, cfg) -> int:
    from exo import systemd
    from shared.config import user_config_path

    config_path = args.config_path or user_config_path()
    if args.action == "print":
        for name, text in systemd.render_units(cfg, systemd.user_paths(cfg, config_path)).items():
            print(f"# ---- {name}\n{text}")
    elif args.action == "install":
        for p in systemd.install_user(cfg, config_path, args.prefix, reload=not args.no_reload):
            print(f"wrote {p}")
        if args.prefix == Path("/"):
            print("enable with: systemctl --user enable --now exo.target")
    else:
        for p in systemd.uninstall_user(args.prefix, reload=not args.no_reload):
            print(f"removed {p}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from exo.systemd import Layout
    from exo.systemd_check import exit_code, run_checks
    from shared.log import configure

    configure("WARNING")  # the model loads log at INFO; the findings are the output
    findings = run_checks(Layout(args.prefix.absolute()), args.config_path)
    for f in findings:
        print(f.line())
    code = exit_code(findings)
    print("ready to start: systemctl start exo.target" if code == 0 else "not ready: fix each FAIL above")
    return code
