"""One loop per machine (issue 33): every process of a loop, and the supervisor that runs them, holds
an exclusive lock before it starts anything, so a second `exo up` (or a second `exo bridge` that
systemd or a shell started) exits at once instead of joining the first loop's router.

A loop is its Zenoh endpoints (`zenoh.connect`, the protocol left out: a secure loop on the same
port is the same loop) in its network namespace: loops in two namespaces on the same port are two
loops; two on one port in one namespace are one too many. The locks are `flock`s on files in one
run folder per namespace, so the kernel releases them when their holder dies (no stale lock after a
SIGKILL); the file holds the holder's PID for the message. The supervisor holds `supervisor.lock`,
each process `<name>.lock`: a process that another loop's process already runs refuses, whoever
started either of them.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import tempfile
from pathlib import Path

from shared.config import ZenohConfig
from shared.errors import ExoError

SYSTEM_RUN_DIR = Path("/run/exo-hlc")


class LoopBusyError(ExoError, RuntimeError):
    """Another loop (or another copy of this process) holds the lock."""


def netns_id() -> str:
    """The network namespace this process is in (the inode of /proc/self/ns/net)."""
    try:
        return str(os.stat("/proc/self/ns/net").st_ino)
    except OSError:
        return "host"


def loop_tag(connect: list[str]) -> str:
    """The loop's name: its endpoints without their protocol, in this network namespace."""
    where = ",".join(sorted(e.split("/", 1)[-1] for e in connect))
    return f"{netns_id()}-{hashlib.sha1(where.encode()).hexdigest()[:10]}"


def run_dir(configured: str = "") -> Path:
    """Where the locks live: `zenoh.lock_dir` where set (systemd: the state folder, which the units
    and the operators share; their /tmp is private), else /run/exo-hlc where it can be made, else
    one under the temporary folder (sticky and world-writable, like /tmp itself)."""
    if configured:
        folder = Path(configured).expanduser()
        folder.mkdir(parents=True, exist_ok=True)
        return folder
    for folder in (SYSTEM_RUN_DIR, Path(tempfile.gettempdir()) / "exo-hlc"):
        with contextlib.suppress(OSError):
            folder.mkdir(mode=0o1777, exist_ok=True)
            if not os.access(folder, os.W_OK | os.X_OK):
                continue
            with contextlib.suppress(OSError):
                os.chmod(folder, 0o1777)  # mkdir's mode is masked by the umask
            return folder
    raise LoopBusyError("no folder to hold the loop's lock in (set zenoh.lock_dir)")


class LoopLock:
    """`with LoopLock(cfg.zenoh, "bridge"):` — held until the block ends or the process dies."""

    def __init__(self, zenoh: ZenohConfig, holder: str) -> None:
        self.endpoints, self.holder = list(zenoh.connect), holder
        self.path = run_dir(zenoh.lock_dir) / f"loop-{loop_tag(zenoh.connect)}.{holder}.lock"
        self._fd: int | None = None

    def acquire(self) -> LoopLock:
        fd = self._locked()
        if fd is None:
            raise LoopBusyError(self.busy_message())
        with contextlib.suppress(OSError):  # a file another user made may be read-only to us
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def _locked(self) -> int | None:
        """A descriptor holding the lock, None where another holds it."""
        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        return fd

    def _open(self) -> int:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:
            fd = os.open(self.path, os.O_RDONLY)  # flock needs no write access
        return fd

    def owner_pid(self) -> int | None:
        with contextlib.suppress(OSError, ValueError):
            return int(self.path.read_text().split()[0])
        return None

    def is_held(self) -> bool:
        """Whether someone (not this object) holds it now."""
        if self._fd is not None:
            return False
        fd = self._locked()  # a probe: the file keeps naming its last holder
        if fd is None:
            return True
        os.close(fd)
        return False

    def busy_message(self) -> str:
        pid = self.owner_pid()
        who = "an exo-hlc loop" if self.holder == "supervisor" else f"its {self.holder} process"
        return (f"{who} already runs on {','.join(self.endpoints)} (PID {pid if pid else '?'}): stop it first,"
                " or run this one on other endpoints (--set zenoh.connect=... zenoh.router_listen=...)")

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> LoopLock:
        return self if self._fd is not None else self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
