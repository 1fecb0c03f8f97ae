"""The e-stop line: a local Unix datagram socket on which the bridge accepts one word, `estop`.

A shell's `exo pilot command --mode estop` is a new process; its way over Zenoh (session, route
matching, the router, the bridge's subscriber) waits behind the loaded control path for as long as the
machine is busy. This line is the wire to the bridge a hardware stop button would be: the command
sends one datagram before it loads anything else, the bridge's listener latches the e-stop and sends
the stop frame at once; the Zenoh command follows (the services and the recording hear it there).

Only a stop is accepted here, never a release or any other command: stopping is the safe direction,
so the socket needs no authentication beyond its file mode (owner and group), and a stray datagram
can do no more than an operator pressing e-stop. Its path is `bridge.estop_socket`, or, left empty,
an abstract socket named after the loop (shared/loop_lock.py `loop_tag`): abstract names belong to
their network namespace, so two loops on the same endpoints in two namespaces each have their own
line (a file in /tmp, as before issue 33, was shared by both), and a private test loop has its own.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from collections.abc import Callable
from pathlib import Path

from shared.loop_lock import loop_tag

WORD = b"estop"
CLOSE_POLL_S = 0.2  # how soon close() is noticed; a datagram wakes the thread at once
SOCKET_MODE = 0o660  # the bridge's user and its group (the operators' group under systemd)


def socket_path(estop_socket: str, connect: list[str]) -> Path | str:
    """The configured socket file, else the loop's abstract name (a str beginning with NUL)."""
    if estop_socket:
        return Path(estop_socket)
    return f"\0exo-hlc-estop-{loop_tag(connect)}"


def _is_abstract(address: Path | str) -> bool:
    return isinstance(address, str) and address.startswith("\0")


def send_estop(path: Path | str) -> bool:
    """One datagram to the bridge; False where no bridge listens (no socket, or nobody bound to it)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        try:
            s.sendto(WORD, str(path))
        except OSError:  # FileNotFoundError, ConnectionRefusedError (a stale socket file), EACCES
            return False
    return True


class EstopLine:
    """The bridge's end: a thread that calls `on_estop` for every `estop` datagram."""

    def __init__(self, path: Path | str, on_estop: Callable[[], None], on_other: Callable[[bytes], None]) -> None:
        self.path, self.on_estop, self.on_other = path, on_estop, on_other
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._inode: int | None = None
        if _is_abstract(path):
            self._sock.bind(str(path))  # taken while a bridge of this loop lives; freed when it dies
        else:
            path = Path(path)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # a socket left by a killed bridge
            path.parent.mkdir(parents=True, exist_ok=True)
            self._sock.bind(str(path))
            os.chmod(path, SOCKET_MODE)
            self._inode = path.stat().st_ino  # close() removes only its own socket file, not a successor's
        self._sock.settimeout(CLOSE_POLL_S)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="estop-line", daemon=True)

    def start(self) -> EstopLine:
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._closing.is_set():
            try:
                data = self._sock.recv(64)
            except TimeoutError:
                continue
            except OSError:
                return  # closed
            if data.strip() == WORD:
                self.on_estop()
            else:
                self.on_other(data)

    def close(self) -> None:
        self._closing.set()
        if self._thread.ident is not None:
            self._thread.join(timeout=1.0)
        self._sock.close()
        if self._inode is None:
            return
        path = Path(self.path)
        with contextlib.suppress(OSError):
            if path.stat().st_ino == self._inode:
                path.unlink()
