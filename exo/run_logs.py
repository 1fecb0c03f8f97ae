"""`exo up`'s logs: every process's stderr in its own file, the terminal shown what a person reads.

Each run gets a folder `<log.dir>/exo-up-<stamp>/` with `<process>.log` per supervised process and
`supervisor.log`. A process writes its stderr straight into its file (a file never blocks a control
process on a slow reader, as a pipe to the supervisor could), and a restart appends to the same file.
The supervisor tails the files: log lines go on to the terminal as they are; a traceback stays in
the file, and the terminal gets one line naming its error and the file, once per distinct error of
a process, not on every restart of a crash loop (issue 35).
"""

from __future__ import annotations

import shutil
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

KEEP_RUNS = 20  # older run folders are removed when a run starts
POLL_S = 0.1
TRACEBACK_START = "Traceback (most recent call last):"
# Lines between the tracebacks of one chained exception.
CHAINING = ("During handling of the above exception", "The above exception was the direct cause")


class TracebackFilter:
    """Splits a process's stderr lines into those for the terminal and tracebacks, each reduced to
    its error line (the last exception's `Type: message`)."""

    def __init__(self) -> None:
        self._in_traceback = False
        self._error: str | None = None  # the error line of the traceback being read, once seen

    def feed(self, line: str) -> tuple[str | None, str | None]:
        """(a line for the terminal, the error of a traceback that ended before this line)."""
        if not self._in_traceback:
            if line.startswith(TRACEBACK_START):
                self._in_traceback, self._error = True, None
                return None, None
            return line, None
        if self._continues(line):
            return None, None
        error = self.flush()
        passed, _ = self.feed(line)
        return passed, error

    def _continues(self, line: str) -> bool:
        if not line.strip():
            return True
        if line.startswith(TRACEBACK_START) or line.startswith(CHAINING):
            self._error = None  # a chained exception: its last error line is the one that counts
            return True
        if line[0].isspace() or self._error is None:
            if not line[0].isspace():
                self._error = line.strip()
            return True
        return False

    def flush(self) -> str | None:
        """The error of the traceback being read, ending it (no more of it will come)."""
        if not self._in_traceback:
            return None
        error = self._error or "a traceback without an error line"
        self._in_traceback, self._error = False, None
        return error


class ProcessLog:
    """One process's log file: the child's stderr, and the offset the supervisor has read to."""

    def __init__(self, name: str, path: Path) -> None:
        self.name, self.path = name, path
        self._offset = 0
        self._partial = b""
        self._filter = TracebackFilter()
        self.errors: list[str] = []  # every distinct error, in order
        self.last_error: str | None = None

    def for_child(self) -> IO[bytes]:
        """The file a (re)started process writes its stderr to (appended: a restart keeps the past)."""
        return open(self.path, "ab")

    def read(self, ended: bool) -> tuple[list[str], list[str]]:
        """(lines for the terminal, newly seen distinct errors) since the last read. `ended`: nothing
        more of the current traceback will come (the process exited, or a quiet poll)."""
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return [], []
        self._offset += len(data)
        *complete, self._partial = (self._partial + data).split(b"\n")
        lines, errors = [], []
        for raw in complete:
            passed, error = self._filter.feed(raw.decode("utf-8", "replace"))
            if passed is not None:
                lines.append(passed)
            errors += self._note(error)
        if ended or not data:
            errors += self._note(self._filter.flush())
        return lines, errors

    def _note(self, error: str | None) -> list[str]:
        if error is None:
            return []
        self.last_error = error
        if error in self.errors:
            return []
        self.errors.append(error)
        return [error]


class RunLogs:
    """The run's log folder and the thread that relays the processes' files to the terminal."""

    def __init__(self, root: Path, on_error: Callable[[str, str, Path], None], out: IO[str] | None = None) -> None:
        self.dir = new_run_dir(root)
        self.logs: dict[str, ProcessLog] = {}
        self._on_error, self._out = on_error, out or sys.stderr
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay_loop, name="run-logs", daemon=True)

    def of(self, name: str) -> ProcessLog:
        with self._lock:
            if name not in self.logs:
                self.logs[name] = ProcessLog(name, self.dir / f"{name}.log")
            return self.logs[name]

    def start(self) -> None:
        self._thread.start()

    def relay(self, name: str | None = None, ended: bool = False) -> None:
        """Pass on what the files hold now (one process's, or all)."""
        with self._lock:
            logs = [self.logs[name]] if name is not None else list(self.logs.values())
            for log in logs:
                lines, errors = log.read(ended)
                for line in lines:
                    self._out.write(line + "\n")
                if lines:
                    self._out.flush()
                for error in errors:
                    self._on_error(log.name, error, log.path)

    def _relay_loop(self) -> None:
        while not self._stop.wait(POLL_S):
            self.relay()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self.relay(ended=True)


def new_run_dir(root: Path) -> Path:
    """A new folder for this run under `root`, the oldest beyond KEEP_RUNS removed."""
    root.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = root / f"exo-up-{stamp}"
    n = 1
    while path.exists():  # two starts within a second
        n += 1
        path = root / f"exo-up-{stamp}-{n}"
    path.mkdir()
    runs = sorted((p for p in root.glob("exo-up-*") if p.is_dir()), key=lambda p: p.stat().st_mtime)
    for old in runs[:-KEEP_RUNS]:
        shutil.rmtree(old, ignore_errors=True)
    return path
