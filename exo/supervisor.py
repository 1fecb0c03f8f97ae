"""`exo up`: starts the router and every process as separate OS processes, restarts crashed ones
with backoff, and shuts everything down in order on SIGINT/SIGTERM or after `--duration`.

Start order (shared/processes.py): router → recorder → live (Foxglove server) → simulator (with `--sim`) →
bridge → phase → period → trajectory.
Stop order is the reverse, so that the trajectory service stops streaming first (the bridge then
holds the joints), the bridge stops before the simulated PCBs, and the recorder, last before the
router, sees everything from the first announcement to every process's final health message.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from exo.run_logs import ProcessLog, RunLogs
from exo.supervised import PROCESS_NAME_ENV, SUPERVISED_ENV
from shared import keys, processes
from shared.config import Config
from shared.log import get_logger, log_to_file
from shared.node import Node

BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)
HEALTHY_AFTER_S = 20.0  # a process that ran this long has its backoff reset
# A process that fails more often than this stays down (a crash loop restarts nothing good): a `stop`
# fault, `exo status` shows it missing, and `exo up` exits 1 when it ends (issue 35).
RESTART_BUDGET = 5
RESTART_WINDOW_S = 60.0
START_TIMEOUT_S = 60.0  # model loading included
STOP_TIMEOUT_S = 5.0


@dataclass
class ProcessSpec:
    name: str  # also the liveliness name the process announces
    argv: list[str]  # after `exo [global options]`
    module: str  # the module that implements it; a spec whose module is absent is skipped


@dataclass
class Managed:
    spec: ProcessSpec
    proc: subprocess.Popen[bytes] | None = None
    started_at: float = 0.0
    restarts: int = 0
    failures_in_row: int = 0
    next_start_at: float = 0.0
    log: ProcessLog | None = None  # its stderr's file
    exits: list[float] = field(default_factory=list)  # when it exited unasked, within RESTART_WINDOW_S
    given_up: bool = False


def process_specs(cfg: Config, sim: bool, record: str | None, sim_args: list[str] | None = None) -> list[ProcessSpec]:
    """The processes `exo up` runs, in start order (shared/processes.py), with their arguments."""
    wanted = {"always": True, "embedded_router": cfg.zenoh.embedded_router, "record": record is not None,
              "live": cfg.live.enabled, "sim": sim}
    extra = {"recorder": ["--out", record] if record is not None else [], "sim": sim_args or []}
    return [ProcessSpec(p.name, [*p.argv, *extra.get(p.name, [])], p.module)
            for p in processes.PROCESSES if wanted[p.start] and p.available]


class Supervisor:
    def __init__(self, cfg: Config, specs: list[ProcessSpec], global_argv: list[str]) -> None:
        self.cfg, self.global_argv = cfg, global_argv
        self.managed = [Managed(s) for s in specs]
        self.log = get_logger("supervisor")
        self._stop = threading.Event()
        self.node: Node | None = None
        self._alive_sub: Any = None  # the liveliness subscriber, undeclared before the session closes
        self.alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._all_started = False
        self.exit_code = 0
        self.logs = RunLogs(Path(cfg.resolve(cfg.log.dir)), self._on_traceback)

    # -- processes -----------------------------------------------------------------------------
    def _spawn(self, m: Managed) -> None:
        cmd = [sys.executable, "-m", "exo", *self.global_argv, *m.spec.argv]
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISED_ENV: str(os.getpid()),
                                                        PROCESS_NAME_ENV: m.spec.name})
        m.log = self.logs.of(m.spec.name)
        m.log.last_error = None
        with m.log.for_child() as stderr:
            m.proc = subprocess.Popen(cmd, env=env, start_new_session=True, stderr=stderr)
        m.started_at = time.monotonic()
        self.log.info("process started", process=m.spec.name, pid=m.proc.pid, argv=" ".join(m.spec.argv))

    def _wait_alive(self, m: Managed, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._stop.is_set():
            if m.spec.name in self._alive_now():
                return True
            if m.proc is not None and m.proc.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def _alive_now(self) -> set[str]:
        with self._alive_lock:
            return set(self.alive)

    def _on_liveliness(self, sample) -> None:  # zenoh.Sample
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)

    def _open_observer(self) -> None:
        """After the router is up: watch liveliness (the supervisor's own faults go out through it)."""
        self.node = Node("supervisor", self.cfg)
        self._alive_sub = self.node.session.liveliness().declare_subscriber(keys.ALL_ALIVE, self._on_liveliness,
                                                                            history=True)
        self.node.health_extra.append(self._health)
        self.node.start_health()

    def _health(self) -> dict:
        """Which processes it runs and which are missing now (`exo status` checks against it)."""
        alive = self._alive_now()
        names = [m.spec.name for m in self.managed]
        missing = [n for n in names if n not in alive]
        state = "degraded" if self._all_started and missing else ("ok" if self._all_started else "starting")
        counters = {"processes": len(names), "missing": len(missing), **{f"expected:{n}": 1 for n in names},
                    **{f"missing:{n}": 1 for n in missing}}
        return {"state": state, "counters": counters}

    def start_all(self) -> bool:
        for m in self.managed:
            self._spawn(m)
            if m.spec.name == "router":
                # The observer connects through the router, so the router comes first.
                self._open_observer()
            if not self._wait_alive(m, START_TIMEOUT_S):
                code = m.proc.poll() if m.proc else None
                self.log.error("process failed to start", process=m.spec.name, exit_code=code, **self._last_words(m))
                return False
            self.log.info("process alive", process=m.spec.name)
        if self.node is None:
            self._open_observer()
        self._all_started = True
        return True

    def _check_one(self, m: Managed, now: float) -> None:
        if m.given_up:
            return
        if m.proc is None:
            if now >= m.next_start_at:
                self._spawn(m)
                m.restarts += 1
                if self.node:
                    self.node.count(f"restarts:{m.spec.name}")
            return
        code = m.proc.poll()
        if code is None:
            if now - m.started_at > HEALTHY_AFTER_S:
                m.failures_in_row = 0
            return
        m.proc = None
        m.exits = [t for t in m.exits if now - t < RESTART_WINDOW_S] + [now]
        words = self._last_words(m)
        if len(m.exits) > RESTART_BUDGET:
            self._give_up(m, code, words)
            return
        delay = BACKOFF_S[min(m.failures_in_row, len(BACKOFF_S) - 1)]
        m.failures_in_row += 1
        m.next_start_at = now + delay
        self.log.warning("process exited, restarting", process=m.spec.name, exit_code=code, backoff_s=delay, **words)
        if self.node:
            self.node.fault(
                "process_restart", f"{m.spec.name} exited with {code}; restart in {delay:.1f} s", severity="warning"
            )

    def _last_words(self, m: Managed) -> dict[str, str]:
        """What a process that ended left in its log: its last traceback's error line, and the file."""
        if m.log is None:
            return {}
        self.logs.relay(m.spec.name, ended=True)
        words = {"log": str(m.log.path)}
        return {"error": m.log.last_error, **words} if m.log.last_error else words

    def _on_traceback(self, name: str, error: str, path: Path) -> None:
        """A process's traceback, the first time its error is seen: one line; the traceback is in `path`."""
        self.log.error("process raised", process=name, error=error, log=str(path))

    def _give_up(self, m: Managed, code: int, words: dict[str, str]) -> None:
        """Past its restart budget the process stays down: one error line, a `stop` fault, exit 1."""
        m.given_up = True
        self.exit_code = 1
        last = f": {words['error']}" if "error" in words else ""
        where = words.get("log", "the log above")
        why = (f"{m.spec.name} exited {len(m.exits)} times within {RESTART_WINDOW_S:g} s (last with {code}{last}):"
               f" not restarted again; see {where}, fix the cause, then restart exo up")
        self.log.error("process given up", process=m.spec.name, exit_code=code, exits=len(m.exits), **words)
        if self.node:
            self.node.count(f"given_up:{m.spec.name}")
            self.node.fault("process_given_up", why, severity="stop")

    def monitor(self, duration_s: float | None) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not self._stop.wait(0.1):
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            for m in self.managed:
                self._check_one(m, now)

    def stop_all(self) -> None:
        for m in reversed(self.managed):
            if m.spec.name == "router":
                self._close_observer()  # last words before the router goes
            self._terminate(m)
        self._close_observer()

    def _close_observer(self) -> None:
        if self.node is None:
            return
        if self._alive_sub is not None:
            with contextlib.suppress(Exception):  # a session already closed by the router's end
                self._alive_sub.undeclare()
            self._alive_sub = None
        self.node.close()
        self.node = None

    def _terminate(self, m: Managed) -> None:
        if m.proc is None or m.proc.poll() is not None:
            return
        m.proc.send_signal(signal.SIGTERM)
        try:
            m.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.log.warning("process did not stop, killing", process=m.spec.name)
            m.proc.kill()
            m.proc.wait()
        self.log.info("process stopped", process=m.spec.name, exit_code=m.proc.returncode)

    def request_stop(self, *_: object) -> None:
        self._stop.set()

    def run(self, duration_s: float | None) -> int:
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGTERM, self.request_stop)
        names = ", ".join(m.spec.name for m in self.managed)
        log_to_file(self.logs.dir / "supervisor.log")
        self.logs.start()
        self.log.info("starting", processes=names, logs=str(self.logs.dir))
        try:
            if not self.start_all():
                self.exit_code = 1
            elif not self._stop.is_set():
                self.log.info("all processes alive", processes=names)
                self.monitor(duration_s)
        finally:
            self.stop_all()
            self.logs.close()
        self.log.info("stopped", exit_code=self.exit_code)
        return self.exit_code


def default_recording_path(cfg: Config) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path(cfg.resolve(cfg.record.dir)) / f"exo-{stamp}.mcap")

