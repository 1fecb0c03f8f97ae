"""The command line's boundary: every file, folder and output path a user hands to `exo` is checked here.

A user error (missing, unreadable, empty, truncated or wrong-kind file; a folder where a file is
expected; an output that cannot be written) raises `UserError`; `exo.cli.main` prints it as ONE line
`exo <command>: <what> (<path or key>)` on stderr and exits 2. Anything else is an internal error: a
traceback, exit 1. Outputs are written under a temporary name and renamed, so a failure never leaves a
half-written file behind. Checks run before any heavy import or work, so a bad path fails in well under
a second.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

from shared.errors import ExoError

Kind = Literal["parquet", "mcap", "artifact", "any"]
PARQUET_MAGIC = b"PAR1"
MCAP_MAGIC = b"\x89MCAP0\r\n"
ARTIFACT_MAGIC = b"EXO-HLC-ARTIFACT\n"
KIND_NAMES = {"parquet": "a Parquet table", "mcap": "an MCAP recording", "artifact": "an exo-hlc model artifact"}


class UserError(ExoError):
    """A bad path, file or value given by the user: one line `<what> (<where>)`, exit 2."""

    def __init__(self, what: str, where: str | os.PathLike[str] | None = None) -> None:
        self.what, self.where = what, None if where is None else str(where)
        super().__init__(f"{what} ({self.where})" if self.where else what)


def os_reason(exc: OSError) -> str:
    """A short reason for an OSError, without the path (the caller names the path)."""
    if exc.errno == errno.ENOENT:
        return "no such file or folder"
    return (exc.strerror or type(exc).__name__).lower()


def _sniff(head: bytes) -> str | None:
    for kind, magic in (("mcap", MCAP_MAGIC), ("parquet", PARQUET_MAGIC), ("artifact", ARTIFACT_MAGIC)):
        if head.startswith(magic):
            return kind
    return None


def input_file(path: str | os.PathLike[str], kind: Kind = "any", what: str = "file") -> Path:
    """`path` as a readable, non-empty regular file whose first bytes say it is of `kind`."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise UserError(f"{what}: {os_reason(exc)}", path) from exc
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"{what}: a folder, expected a file", path)
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{what}: not a regular file", path)
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            f.seek(max(0, st.st_size - len(PARQUET_MAGIC)))
            tail = f.read()
    except OSError as exc:
        raise UserError(f"{what}: cannot read: {os_reason(exc)}", path) from exc
    if not head:
        raise UserError(f"{what}: empty file", path)
    if kind == "any":
        return path
    found = _sniff(head)
    if found != kind:
        is_ = f"{KIND_NAMES[found]}, expected" if found else "not"
        raise UserError(f"{what}: {is_} {KIND_NAMES[kind]}", path)
    if kind == "parquet" and (st.st_size < 12 or tail != PARQUET_MAGIC):
        raise UserError(f"{what}: truncated Parquet table (no footer)", path)
    return path


def input_dir(path: str | os.PathLike[str], what: str = "folder") -> Path:
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise UserError(f"{what}: {os_reason(exc)}", path) from exc
    if not stat.S_ISDIR(st.st_mode):
        raise UserError(f"{what}: not a folder", path)
    try:
        os.listdir(path)
    except OSError as exc:
        raise UserError(f"{what}: cannot read: {os_reason(exc)}", path) from exc
    return path


def _creatable(path: Path, what: str) -> None:
    """The first existing ancestor of `path` is a writable folder, so `path` can be created."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{what}: cannot create it, {parent} is not a folder", path)
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UserError(f"{what}: cannot create it, {parent} is not writable", path)
            return


def output_file(path: str | os.PathLike[str], what: str = "output file") -> Path:
    """`path` as a file that can be (over)written: not a folder, under a folder that exists or can be made."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what}: a folder, expected a file", path)
    if path.exists() and not os.access(path, os.W_OK):
        raise UserError(f"{what}: not writable", path)
    _creatable(path, what)
    return path


def output_dir(path: str | os.PathLike[str], what: str = "output folder") -> Path:
    """`path` as a folder that exists or can be made."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{what}: not a folder", path)
    if path.is_dir() and not os.access(path, os.W_OK | os.X_OK):
        raise UserError(f"{what}: not writable", path)
    _creatable(path, what)
    return path


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write atomically: a temporary name in the same folder, then a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write: {os_reason(exc)}", path) from exc
    return path


def stride_tables(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Each path a readable standard stride table (Parquet with the required columns)."""
    checked = [input_file(p, "parquet", "stride table") for p in paths]  # before the slow imports
    import pyarrow
    import pyarrow.parquet as pq

    from shared.gaitdata.table import REQUIRED_COLUMNS

    for path in checked:
        try:
            names = set(pq.read_schema(path).names)
        except (OSError, pyarrow.ArrowException) as exc:
            raise UserError(f"stride table: unreadable Parquet: {' '.join(str(exc).split())}", path) from exc
        missing = [c for c in REQUIRED_COLUMNS if c not in names]
        if missing:
            raise UserError(f"stride table: not a standard stride table, missing columns {missing}", path)
    return checked


def recordings(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Each path an MCAP file (by its magic), and at least one message among them: an MCAP file with no
    message (finished empty, or cut short before its first chunk) is a different error from a non-MCAP file."""
    checked = [input_file(p, "mcap", "recording") for p in paths]
    from recorder.reader import scan

    if not any(next(iter(scan(p)), None) is not None for p in checked):  # stops at the first message
        where = ", ".join(map(str, checked))
        raise UserError("recording: an MCAP file with no readable message (empty, or cut short before the first "
                        "chunk)", where)
    return checked
