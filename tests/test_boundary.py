"""Every `exo` command's boundary, one table: each path argument given every kind of bad input.

A row is (command, argument, how to put the bad path on the command line, family); each family
expands into its bad kinds (missing, empty, random bytes, truncated valid file, a valid file of another
kind, a folder, no read permission ...). Each case runs `python -m exo` in its own folder and asserts
exit 2, ONE stderr line naming the path, no traceback and nothing written. The other arguments of a
row are good values, so the command would run on if the bad one slipped through; `--duration` bounds
the commands that would start processes.

No read permission: tests usually run as root, for whom mode 000 does not stop reads. As root, the child
is started without CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH (dropped from its bounding set with
prctl(PR_CAPBSET_DROP) before exec), so a mode-000 file is unreadable for it exactly as for a user; where
that cannot be done the row is skipped with the reason.

`test_every_path_argument_has_rows` walks the argparse tree: a new path argument (type=Path, or a
metavar naming a file, folder or path) without rows here, or a row for an argument that is gone, fails.
"""

from __future__ import annotations

import ctypes
import json
import os
import random
import re
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import exo_cmd, needs_data

from shared.config import PROJECT_ROOT, default_config_text

MODELS = PROJECT_ROOT / "models"


# -- the good files every family draws from, made once -------------------------------------------------
@dataclass
class Kit:
    table: Path  # a small valid standard stride table
    recording: Path  # a small valid MCAP recording, all messages in one chunk
    empty_recording: Path  # a valid MCAP file without messages
    hdf5: Path  # a valid HDF5 file (the container of the embry .mat), without the embry layout
    model: Path  # a valid trajectory artifact
    home: Path  # $HOME of the children: caches (matplotlib's) are made once, never in a case folder
    site_table: Path  # another valid table (`exo eval --fit-offset` refuses one among --data)


def _write_recording(path: Path, messages: int, chunk_size: int = 1 << 20) -> None:
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE, chunk_size=chunk_size)
        writer.start(profile="", library="test_boundary")
        channel = writer.register_channel("exo/phase/left", "json", 0)
        for i in range(messages):
            body = json.dumps({"stamp_ns": i * 10_000_000, "source": "test", "seq": i, "phase": i / messages})
            writer.add_message(channel, log_time=i * 10_000_000, data=body.encode(), publish_time=i * 10_000_000)
        writer.finish()


@pytest.fixture(scope="module")
def kit(tmp_path_factory) -> Kit:
    import h5py

    from shared.gaitdata import write_table
    from shared.gaitdata.synth import synthesize

    root = tmp_path_factory.mktemp("kit")
    table = write_table(synthesize(n_subjects=2, speeds=(1.0,), cycles_per_speed=2, seed=0), root / "table.parquet")
    _write_recording(root / "rec.mcap", 200)
    _write_recording(root / "empty.mcap", 0)
    with h5py.File(root / "plain.mat", "w") as f:
        f.create_dataset("x", data=list(range(1000)))
    shutil.copyfile(MODELS / "trajectory.pt", root / "trajectory.pt")
    site = write_table(synthesize(n_subjects=2, speeds=(1.0,), cycles_per_speed=2, seed=1), root / "site.parquet")
    return Kit(table, root / "rec.mcap", root / "empty.mcap", root / "plain.mat", root / "trajectory.pt",
               _mkdir(root / "home"), site)


# -- bad kinds: each makes the bad path inside the case folder and returns it ------------------------------
def _bytes(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _half(src: Path, path: Path) -> Path:
    data = src.read_bytes()
    return _bytes(path, data[: len(data) // 2])


def _unreadable(src: Path, path: Path) -> Path:
    shutil.copyfile(src, path)
    path.chmod(0)
    return path


def _random(path: Path) -> Path:
    return _bytes(path, random.Random(path.name).randbytes(4096))


def _truncated_toml(path: Path) -> Path:
    text = default_config_text()
    cut = text.index("\n[", len(text) // 2) + 4  # inside a table header: "[ra"
    path.write_text(text[:cut])
    return path


def _under_a_file(case: Path, name: str) -> Path:
    (case / "plain-file").write_text("x")
    return case / "plain-file" / name


Make = Callable[[Kit, Path], Path]
FILE_KINDS: dict[str, dict[str, Make]] = {
    "table": {
        "missing": lambda k, c: c / "nope.parquet",
        "empty": lambda k, c: _bytes(c / "empty.parquet", b""),
        "random": lambda k, c: _random(c / "random.parquet"),
        "truncated": lambda k, c: _half(k.table, c / "cut.parquet"),
        "other-kind": lambda k, c: shutil.copyfile(k.recording, c / "rec.parquet"),
        "folder": lambda k, c: _mkdir(c / "dir.parquet"),
        "unreadable": lambda k, c: _unreadable(k.table, c / "locked.parquet"),
    },
    "mcap": {
        "missing": lambda k, c: c / "nope.mcap",
        "empty": lambda k, c: _bytes(c / "empty.mcap", b""),
        "random": lambda k, c: _random(c / "random.mcap"),
        "truncated": lambda k, c: _half(k.recording, c / "cut.mcap"),
        "other-kind": lambda k, c: shutil.copyfile(k.table, c / "table.mcap"),
        "folder": lambda k, c: _mkdir(c / "dir.mcap"),
        "unreadable": lambda k, c: _unreadable(k.recording, c / "locked.mcap"),
        "no-messages": lambda k, c: shutil.copyfile(k.empty_recording, c / "nothing.mcap"),
    },
    "toml": {
        "missing": lambda k, c: c / "nope.toml",
        "empty": lambda k, c: _bytes(c / "empty.toml", b""),
        "random": lambda k, c: _random(c / "random.toml"),
        "truncated": lambda k, c: _truncated_toml(c / "cut.toml"),
        "other-kind": lambda k, c: shutil.copyfile(k.recording, c / "rec.toml"),
        "folder": lambda k, c: _mkdir(c / "dir.toml"),
        "unreadable": lambda k, c: _unreadable(k.table, c / "locked.toml"),
    },
    "hdf5": {  # the embry importer's .mat (HDF5)
        "missing": lambda k, c: c / "nope.mat",
        "empty": lambda k, c: _bytes(c / "empty.mat", b""),
        "random": lambda k, c: _random(c / "random.mat"),
        "truncated": lambda k, c: _half(k.hdf5, c / "cut.mat"),
        "other-kind": lambda k, c: shutil.copyfile(k.hdf5, c / "plain.mat"),  # HDF5, not the embry layout
        "folder": lambda k, c: _mkdir(c / "dir.mat"),
        "unreadable": lambda k, c: _unreadable(k.hdf5, c / "locked.mat"),
    },
    "model": {  # a model file inside models.dir
        "empty": lambda k, c: _bytes(_mkdir(c / "models") / "trajectory.pt", b""),
        "random": lambda k, c: _random(_mkdir(c / "models") / "trajectory.pt"),
        "truncated": lambda k, c: _half(k.model, _mkdir(c / "models") / "trajectory.pt"),
        "other-kind": lambda k, c: shutil.copyfile(MODELS / "phase.pt", _mkdir(c / "models") / "trajectory.pt"),
        "folder": lambda k, c: _mkdir(c / "models" / "trajectory.pt"),
        "unreadable": lambda k, c: _unreadable(k.model, _mkdir(c / "models") / "trajectory.pt"),
    },
    "in-dir": {
        "missing": lambda k, c: c / "no-such-dir",
        "a-file": lambda k, c: _bytes(c / "a-file", b"x"),
    },
    "model-dir": {
        "missing": lambda k, c: c / "no-such-dir",
        "a-file": lambda k, c: _bytes(c / "a-file", b"x"),
        "empty-folder": lambda k, c: _mkdir(c / "empty-dir"),
    },
    "out-file": {
        "a-folder": lambda k, c: _mkdir(c / "out.json"),
        "under-a-file": lambda k, c: _under_a_file(c, "out.json"),
    },
    "out-dir": {
        "a-file": lambda k, c: _bytes(c / "out", b"x"),
        "under-a-file": lambda k, c: _under_a_file(c, "out"),
    },
}


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


# -- the table ------------------------------------------------------------------------------------------
Argv = Callable[[Path, Kit, Path], list[str]]  # (bad path, kit, case folder) -> arguments after `exo`


@dataclass(frozen=True)
class Row:
    command: str  # the parser's prog, e.g. "exo data info"
    argument: str  # the argparse dest, or a config key such as "models.dir"
    family: str
    argv: Argv
    kinds: tuple[str, ...] = ()  # a subset of the family's kinds (default: all)


def _out(c: Path) -> str:
    return str(c / "result" / "out.json")


SERVICE = ["--set", "zenoh.connect=['tcp/127.0.0.1:9']", "--set", "zenoh.router_listen=['tcp/127.0.0.1:9']"]
PROFILE = ["--age", "30", "--sex", "F", "--height", "1.7", "--mass", "62", "--wait", "0"]
ROWS = [
    Row("exo eval", "data", "table", lambda p, k, c: ["eval", "--data", str(p), "--json", _out(c)]),
    Row("exo eval", "json", "out-file", lambda p, k, c: ["eval", "--data", str(k.table), "--json", str(p)]),
    Row("exo eval", "plots", "out-dir",
        lambda p, k, c: ["eval", "--data", str(k.table), "--json", _out(c), "--plots", str(p)]),
    Row("exo eval", "models", "model-dir",
        lambda p, k, c: ["eval", "--data", str(k.table), "--json", _out(c), "--models", str(p)]),
    Row("exo eval", "fit_offset", "table",
        lambda p, k, c: ["eval", "--data", str(k.table), "--json", _out(c), "--fit-offset", str(p),
                         "--fit-offset-out", str(c / "result" / "phase.pt")]),
    Row("exo eval", "fit_offset_out", "out-file",
        lambda p, k, c: ["eval", "--data", str(k.table), "--json", _out(c), "--fit-offset", str(k.site_table),
                         "--fit-offset-out", str(p)]),
    Row("exo keypoints report", "data", "table",
        lambda p, k, c: ["keypoints", "report", "--data", str(p), "--json", _out(c)]),
    Row("exo keypoints report", "json", "out-file",
        lambda p, k, c: ["keypoints", "report", "--data", str(k.table), "--json", str(p)]),
    Row("exo keypoints report", "plots", "out-dir",
        lambda p, k, c: ["keypoints", "report", "--data", str(k.table), "--json", _out(c), "--plots", str(p)]),
    Row("exo data import", "path", "hdf5", lambda p, k, c: ["data", "import", "embry", str(p), "-o", _out(c)]),
    Row("exo data import", "path", "in-dir", lambda p, k, c: ["data", "import", "fukuchi", str(p), "-o", _out(c)]),
    Row("exo data import", "check", "table",
        lambda p, k, c: ["data", "import", "c3d", str(c), "--check", str(p), "-o", _out(c)]),
    Row("exo data import", "out", "out-file", lambda p, k, c: ["data", "import", "embry", str(k.hdf5), "-o", str(p)]),
    Row("exo data info", "files", "table", lambda p, k, c: ["data", "info", str(k.table), str(p)]),
    Row("exo data synth", "out", "out-file", lambda p, k, c: ["data", "synth", "-o", str(p)]),
    Row("exo train", "data", "table",
        lambda p, k, c: ["train", "period", "--data", str(p), "--out", str(c / "models")]),
    Row("exo train", "out", "out-dir", lambda p, k, c: ["train", "period", "--data", str(k.table), "--out", str(p)]),
    Row("exo train", "report", "out-dir",
        lambda p, k, c: ["train", "period", "--data", str(k.table), "--out", str(c / "m"), "--report", str(p)]),
    Row("exo train", "data.dir", "in-dir",
        lambda p, k, c: ["--set", f"data.dir='{p}'", "train", "period", "--out", str(c / "models")]),
    Row("exo replay", "files", "mcap", lambda p, k, c: [*SERVICE, "replay", str(p), "--rate", "0"]),
    Row("exo replay", "models", "model-dir", lambda p, k, c: ["replay", str(k.recording), "--offline", "--models",
                                                             str(p), "--out", str(c / "new.mcap")]),
    Row("exo replay", "out", "out-file", lambda p, k, c: ["replay", str(k.recording), "--offline", "--out", str(p)]),
    Row("exo replay", "json", "out-file", lambda p, k, c: ["replay", str(k.recording), "--offline", "--out",
                                                          str(c / "new.mcap"), "--json", str(p)]),
    Row("exo report", "files", "mcap", lambda p, k, c: ["report", str(p), "--out", str(c / "report")]),
    Row("exo report", "out", "out-dir", lambda p, k, c: ["report", str(k.recording), "--out", str(p)]),
    Row("exo record", "recover", "mcap", lambda p, k, c: ["record", "--recover", str(p), "-o", str(c / "fixed.mcap")]),
    Row("exo record", "output", "out-file", lambda p, k, c: ["record", "--recover", str(k.recording), "-o", str(p)]),
    Row("exo service", "models.dir", "model-dir",
        lambda p, k, c: [*SERVICE, "--set", f"models.dir='{p}'", "service", "trajectory", "--duration", "1"]),
    Row("exo service", "models.dir", "model",
        lambda p, k, c: [*SERVICE, "--set", f"models.dir='{p.parent}'", "service", "trajectory", "--duration", "1"]),
    # the global --config, read by every command through one function (`exo up` would start everything)
    Row("exo", "config", "toml", lambda p, k, c: ["--config", str(p), *SERVICE, "up", "--sim", "--duration", "1"]),
    Row("exo up", "record", "out-file",
        lambda p, k, c: [*SERVICE, "up", "--sim", "--duration", "1", "--record", str(p)]),
    Row("exo systemd", "prefix", "out-dir", lambda p, k, c: ["systemd", "install", "--no-reload", "--prefix", str(p)]),
    Row("exo pilot profile", "pilot.state_file", "out-file",
        lambda p, k, c: [*SERVICE, "--set", f"pilot.state_file='{p}'", "pilot", "profile", *PROFILE]),
    Row("exo pilot show", "pilot.state_file", "toml",
        lambda p, k, c: ["--set", f"pilot.state_file='{p}'", "pilot", "show"],
        kinds=("empty", "random", "truncated", "other-kind", "folder", "unreadable")),
    Row("exo calibrate", "recording", "mcap", lambda p, k, c: ["calibrate", "--from", str(p), "--dry-run"]),
    Row("exo calibrate", "pilot.state_file", "out-file",
        lambda p, k, c: ["--set", f"pilot.state_file='{p}'", "calibrate", "--from", str(k.recording)]),
    Row("exo certs init", "dir", "out-dir", lambda p, k, c: ["certs", "init", str(p)]),
    Row("exo certs show", "dir", "in-dir", lambda p, k, c: ["certs", "show", str(p)]),
    Row("exo certs enable", "dir", "in-dir",
        lambda p, k, c: ["--config", str(c / "site.toml"), "certs", "enable", str(p)]),
    Row("exo bench", "json", "out-file", lambda p, k, c: ["bench", "--json", str(p), "--e2e-seconds", "1"]),
    Row("exo bench", "models", "in-dir",
        lambda p, k, c: ["bench", "--json", _out(c), "--models", str(p), "--e2e-seconds", "1"]),
]
# Path arguments that are never opened by the command itself, with the reason.
EXEMPT = {
    ("exo record", "out"): "the recorder process runs on without a writable folder, as a fault (test_recorder.py)",
    ("exo systemd", "config_path"): "only written into the units' EXO_CONFIG=, read by the services at start",
}
CONFIG_KEYS = {"models.dir", "data.dir", "pilot.state_file"}


def _cases() -> list:
    out = []
    for row in ROWS:
        for kind in row.kinds or FILE_KINDS[row.family]:
            command = row.command.removeprefix("exo ").replace(" ", "-")
            case_id = f"{command}:{row.argument}:{row.family}:{kind}"
            out.append(pytest.param(row, kind, id=case_id))
    return out


CASES = _cases()


# -- running a case -------------------------------------------------------------------------------------
def _drop_dac_capabilities() -> None:
    """preexec_fn for a root child: without these two capabilities root obeys file modes like anyone."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP) refused")


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if "__pycache__" not in p.parts}


def _run(argv: list[str], case: Path, home: Path, unreadable: bool) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXO")}
    env["HOME"] = str(home)  # nothing lands in the real ~/.local/state
    preexec = _drop_dac_capabilities if unreadable and os.geteuid() == 0 else None
    try:
        return subprocess.run(exo_cmd(*argv), cwd=case, env=env, capture_output=True, text=True, timeout=60,
                              preexec_fn=preexec)
    except subprocess.SubprocessError as exc:
        if preexec is None or isinstance(exc, subprocess.TimeoutExpired):
            raise
        pytest.skip(f"running as root and cannot drop CAP_DAC_OVERRIDE for the child ({exc})")


@pytest.mark.parametrize(("row", "kind"), CASES)
def test_bad_path_gives_one_line_and_exit_2(row: Row, kind: str, kit: Kit, tmp_path: Path):
    case = _mkdir(tmp_path / "case")
    bad = Path(FILE_KINDS[row.family][kind](kit, case))
    before = _tree(case)
    done = _run(row.argv(bad, kit, case), case, kit.home, unreadable=kind == "unreadable")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, f"rc {done.returncode}\n{done.stdout}\n{done.stderr}"
    assert "Traceback" not in done.stderr
    assert len(lines) == 1, done.stderr
    assert str(bad) in lines[0], lines[0]
    assert _tree(case) == before, f"left behind: {sorted(_tree(case) - before)}"


def test_the_table_is_large_enough():
    assert len(CASES) >= 60


# -- the table covers the parser ------------------------------------------------------------------------
PATH_METAVAR = re.compile(r"FILE|DIR|PATH|\.[a-z0-9]+$")


def _path_arguments() -> set[tuple[str, str]]:
    """(prog, dest) of every argument in the parser tree that names a file or folder."""
    import argparse

    from exo.cli import build_parser

    found: set[tuple[str, str]] = set()

    def walk(parser: argparse.ArgumentParser) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for child in action.choices.values():
                    walk(child)
            elif action.type is Path or PATH_METAVAR.search(str(action.metavar or "")):
                found.add((parser.prog, action.dest))

    walk(build_parser())
    return found


def test_every_path_argument_has_rows():
    arguments = _path_arguments()
    covered = {(r.command, r.argument) for r in ROWS}
    missing = arguments - covered - set(EXEMPT)
    assert not missing, f"path arguments without rows in tests/test_boundary.py: {sorted(missing)}"
    stale = {c for c in covered if c not in arguments and c[1] not in CONFIG_KEYS}
    assert not stale, f"rows for arguments that no longer exist: {sorted(stale)}"
    assert ("exo eval", "data") in arguments and ("exo replay", "files") in arguments  # the walk works


# -- the cases, beyond the table ----------------------------------------------------------------
@needs_data(MODELS / "trajectory.pt")
def test_eval_on_stride_times_without_joint_curves_scores_phase_as_n_0(kit: Kit, tmp_path: Path):
    import numpy as np
    import pandas as pd

    from shared.gaitdata.table import CURVE_COLUMNS

    df = pd.read_parquet(kit.table)
    for column in CURVE_COLUMNS:
        df[column] = [np.full(101, np.nan)] * len(df)
    table = tmp_path / "times-only.parquet"
    df.to_parquet(table)
    out = tmp_path / "eval.json"
    done = subprocess.run(exo_cmd("eval", "--data", str(table), "--json", str(out)), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert result["phase"]["n"] == 0 and "no evaluation cycle" in result["phase"]["note"]
    assert {"trajectory", "period"} <= set(result)  # the other sections went on


def test_replay_and_report_tell_no_mcap_from_no_messages(kit: Kit, tmp_path: Path):
    junk = _bytes(tmp_path / "notes.mcap", b"just some text\n")
    for argv in (["replay", str(junk)], ["report", str(junk), "--out", str(tmp_path / "r")]):
        done = subprocess.run(exo_cmd(*argv), capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "not an MCAP recording" in done.stderr, done.stderr
    empty = str(kit.empty_recording)
    for argv in (["replay", empty], ["report", empty, "--out", str(tmp_path / "r")]):
        done = subprocess.run(exo_cmd(*argv), capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and "no readable message" in done.stderr, done.stderr
    assert not (tmp_path / "r").exists()


def test_report_on_a_truncated_recording_reports_what_it_read_and_exits_2(kit: Kit, tmp_path: Path):
    """Issue 35: a truncated file is reported up to its last readable chunk, with one line in the
    terminal and the user error's exit status (it exited 0, saying nothing)."""
    whole = tmp_path / "chunks.mcap"
    _write_recording(whole, 200, chunk_size=2048)  # several chunks: the first ones survive the cut
    data = whole.read_bytes()
    cut = _bytes(tmp_path / "cut.mcap", data[: len(data) * 3 // 4])
    done = subprocess.run(exo_cmd("report", str(cut), "--out", str(tmp_path / "r")), capture_output=True, text=True,
                          timeout=120)
    lines = [line for line in done.stderr.splitlines() if line.startswith("exo report:")]
    assert done.returncode == 2 and len(lines) == 1 and "truncated" in lines[0], done.stderr[-2000:]
    assert (tmp_path / "r" / "index.html").exists()


def test_report_on_a_good_recording_still_works(kit: Kit, tmp_path: Path):
    done = subprocess.run(exo_cmd("report", str(kit.recording), "--out", str(tmp_path / "r")), capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "200 messages" in done.stdout and (tmp_path / "r" / "index.html").exists()
