"""The exit statuses the README names are the ones each command's `--help` lists (issue 35, item 5):
one table per command (its module's EXIT_STATUS, beyond the shared exo/cli.py EXIT_STATUS)."""

from __future__ import annotations

import importlib
import re

from conftest import run_exo

from exo.cli import EXIT_STATUS
from shared.config import PROJECT_ROOT


def _command_rows() -> list[tuple[list[str], set[int]]]:
    """The README's Commands table: per row, the commands its first cell names and the exit codes
    its text mentions."""
    text = (PROJECT_ROOT / "README.md").read_text()
    table = text.split("## Commands", 1)[1].split("\n\n", 1)[0]
    rows = []
    for line in [x for x in table.splitlines() if x.startswith("| `exo ")]:
        first, _, rest = line.strip("|").partition(" | ")
        rows.append((re.findall(r"`exo (\w+)", first), {int(n) for n in re.findall(r"exit (\d)", rest)}))
    return rows


def _own(command: str) -> dict[int, str]:
    return getattr(importlib.import_module(f"exo.commands.{command}"), "EXIT_STATUS", {})


def test_every_exit_status_the_readme_names_is_the_commands_own_and_the_other_way_round():
    import pkgutil

    import exo.commands

    rows = _command_rows()
    every = {m.name for m in pkgutil.iter_modules(exo.commands.__path__)}
    assert every <= {c for commands, _ in rows for c in commands}, "a command missing from the README's table"
    for commands, mentioned in rows:
        own = set().union(*(_own(c) for c in commands))
        assert mentioned <= own, f"README row of {commands} names exit {sorted(mentioned - own)}, not theirs"
        omitted = set(_own(commands[0])) - mentioned
        assert not omitted, f"README row of {commands[0]} omits exit {sorted(omitted)}"
    shared = " ".join((PROJECT_ROOT / "README.md").read_text().split("Exit codes:", 1)[1].split("\n\n")[0].split())
    for code, what in EXIT_STATUS.items():  # the README's paragraph says what the shared table says
        assert f"{code} {what.split(',')[0].split(' (')[0]}" in shared, (code, shared)


def test_help_lists_every_exit_status_of_the_command():
    for command in ("up", "status", "pilot", "report", "certs"):
        done = run_exo(command, "--help", timeout=60)
        flat = " ".join(done.stdout.split())
        assert done.returncode == 0 and "exit status: 0 done;" in flat, done.stdout[-500:]
        for code, what in _own(command).items():
            assert f"{code} {EXIT_STATUS[code]} (here: {what})" in flat, (command, code, flat[-600:])
