"""`exo`: every sub-command of the controller. Run `exo --help`."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import pkgutil
import sys
from typing import Any

import exo.commands
from exo.boundary import UserError
from shared.config import Config, ConfigError, load_config
from shared.log import configure
from shared.loop_lock import LoopBusyError


def parse_set(items: list[str]) -> dict[str, Any]:
    """`--set a.b=1` pairs to a dict of dotted keys; values are TOML literals or bare strings."""
    from shared.config import _parse_value

    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        out[key.strip()] = _parse_value(value.strip())
    return out


def config_from_args(args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Config:
    overrides = parse_set(args.set or [])
    overrides.update(extra or {})
    cfg = load_config(args.config, overrides)
    configure(args.log_level or cfg.log.level)
    return cfg


def global_argv(args: argparse.Namespace) -> list[str]:
    """The global options of this invocation, to hand on to child processes."""
    argv: list[str] = []
    if args.config:
        argv += ["--config", str(args.config)]
    for item in args.set or []:
        argv += ["--set", item]
    if args.log_level:
        argv += ["--log-level", args.log_level]
    return argv


# What every command's exit status means (README, "Exit codes"); a command module's own EXIT_STATUS
# adds its cases, and `exo COMMAND --help` lists them all.
EXIT_STATUS = {0: "done", 1: "an internal error (a traceback) or a run that ended badly",
               2: "a user error, one line on stderr"}


def exit_statuses(module: Any) -> dict[int, str]:
    own = getattr(module, "EXIT_STATUS", {})
    return {code: f"{EXIT_STATUS[code]} (here: {own[code]})" if code in own else EXIT_STATUS[code]
            for code in sorted(EXIT_STATUS)}


GLOBAL_WITH_VALUE = ("--config", "--set", "--log-level")


def command_of(argv: list[str]) -> str | None:
    """The sub-command `argv` names (the first word after the global options), or None."""
    words = iter(argv)
    for word in words:
        if word in GLOBAL_WITH_VALUE:
            next(words, None)
        elif not word.startswith("-"):
            return word
    return None


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Every sub-command, or (`command`, as `main` passes it) only that one where it exists: a
    one-shot `exo pilot command` then imports one command module, not nineteen."""
    parser = argparse.ArgumentParser(prog="exo", description="exo-hlc: ML high-level exoskeleton controller")
    parser.add_argument("--config", metavar="FILE.toml",
                        help="site config TOML (default: $EXO_CONFIG or ./exo.toml if present)")
    parser.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. rates.control_hz=100"
    )
    parser.add_argument("--log-level", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    names = sorted(m.name for m in pkgutil.iter_modules(exo.commands.__path__))
    for name in [command] if command in names else names:
        module = importlib.import_module(f"exo.commands.{name}")
        module.register(sub)
        sub.choices[name].epilog = "exit status: " + "; ".join(
            f"{code} {what}" for code, what in exit_statuses(module).items())
    _name_commands(parser)
    return parser


def _name_commands(parser: argparse.ArgumentParser) -> None:
    """Every (sub-)parser sets `command_prog` (e.g. "exo data info"), the prefix of its error lines."""
    parser.set_defaults(command_prog=parser.prog)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _name_commands(child)


def _loop_lock(args: argparse.Namespace) -> contextlib.AbstractContextManager[object]:
    """The lock of a loop's process (`loop_process`: its name, or a function of the arguments that
    gives it or None), taken before the process starts anything (shared/loop_lock.py)."""
    process = getattr(args, "loop_process", None)
    if callable(process):
        process = process(args)
    if not process:
        return contextlib.nullcontext()
    from shared.loop_lock import LoopLock

    return LoopLock(load_config(args.config, parse_set(args.set or [])).zenoh, process)


def main(argv: list[str] | None = None) -> int:
    from exo.supervised import supervised_child_setup

    supervised_child_setup()
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(command_of(argv))
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with _loop_lock(args):
            code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, where a closed pipe is caught, not in the interpreter's teardown
        return code
    except (UserError, ConfigError, LoopBusyError) as exc:  # the user's input: one line, exit 2 (README, Commands)
        print(f"{args.command_prog}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `exo status | head`: the reader is gone; end quietly, as SIGPIPE would
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not raise again
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
