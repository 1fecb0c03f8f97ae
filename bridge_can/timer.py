"""A periodic thread on absolute deadlines: no drift, no busy loop; shared by the watchdog and the simulator."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from shared.log import get_logger
from shared.service import STALL_NS, note_stall

MAX_CATCH_UP = 10  # ticks; further behind than this, the schedule restarts from now


class PeriodicTimer:
    """Calls `fn()` every `period_s` on its own thread. A tick that runs a little late is made up for
    at once (the rate holds on a busy machine); one more than MAX_CATCH_UP periods late restarts the
    schedule (counted in `overruns`), so a stalled machine never gets a long burst. A tick that runs
    `STALL_NS` late is noted as a stall, (due, ran) in CLOCK_MONOTONIC ns, as services note theirs
    (`Health.stalls_ns`): what the process did late is then told apart from what it did wrong."""

    def __init__(self, period_s: float, fn: Callable[[], None], name: str) -> None:
        if period_s <= 0:
            raise ValueError("period_s must be > 0")
        self.period_s, self.fn, self.name = period_s, fn, name
        self.ticks = 0
        self.overruns = 0
        self.errors = 0
        self._stalls: list[tuple[int, int]] = []
        self._stalls_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._log = get_logger(name)

    def start(self) -> PeriodicTimer:
        self._thread.start()
        return self

    def take_stalls(self) -> list[tuple[int, int]]:
        """The stalls since the last call."""
        with self._stalls_lock:
            taken, self._stalls = self._stalls, []
        return taken

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        deadline = time.monotonic()
        while True:
            deadline += self.period_s
            delay = deadline - time.monotonic()
            if delay < -MAX_CATCH_UP * self.period_s:
                self.overruns += 1
                deadline = time.monotonic()
            if self._stop.wait(max(0.0, delay)):
                return
            ran_ns, due_ns = time.monotonic_ns(), int(deadline * 1e9)
            if ran_ns - due_ns >= STALL_NS:  # the lock only then: this runs every tick
                with self._stalls_lock:
                    note_stall(self._stalls, due_ns, ran_ns)
            try:
                self.fn()
            except Exception:
                self.errors += 1  # the tick must survive: it is what keeps joints held
                if self.errors <= 3 or self.errors % 1000 == 0:
                    self._log.error("tick failed", errors=self.errors, exc_info=True)
            self.ticks += 1

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
