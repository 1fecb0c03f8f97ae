"""A child process's stderr read on a thread, with waits for log lines (no fixed sleeps)."""

from __future__ import annotations

import subprocess
import threading


class StderrLog:
    """A child's stderr (e.g. the supervisor's log), read on a thread (a full pipe would stall the
    child); waits for lines."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.text = ""
        self.ended = False  # the process closed its stderr (exited)
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stderr:  # type: ignore[union-attr]
            with self._cond:
                self.text += line
                self._cond.notify_all()
        with self._cond:
            self.ended = True
            self._cond.notify_all()

    def wait_for(self, needle: str, count: int = 1, timeout_s: float = 150.0) -> None:
        def seen() -> bool:
            return self.text.count(needle) >= count

        with self._cond:
            self._cond.wait_for(lambda: seen() or self.ended, timeout_s)
            why = "the process ended first" if self.ended else f"not within {timeout_s} s"
            assert seen(), f"no {needle!r} (x{count}): {why}\n{self.text[-3000:]}"

    def finish(self) -> str:
        self._thread.join(30)
        return self.text
