"""The one runtime of the model services: a `ServiceCore` (pure logic, no I/O) driven by Zenoh.

A core declares the keys it consumes and how often it wants a tick; `run_service` gives each input
key expression an inbox and a thread of its own that feeds every valid message to `core.handle`
(never on Zenoh's receive thread), calls `core.tick` at `core.tick_hz`, one call at a time (a
lock, which also covers publishing what they return, so outputs leave in the order computed).
Messages of one key expression are handled in arrival order; between key expressions the order is
that of the readers' wake-ups (a command and a phase sample a few µs apart may swap). The same cores
run offline (`exo replay --offline`) on recorded messages in recorded order: `drive_offline`. So
online and offline run the same logic.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

import numpy as np

from shared import keys
from shared.artifact import ModelLoadError
from shared.config import Config
from shared.keys import matches
from shared.log import get_logger
from shared.messages import Message, now_ns
from shared.node import Inbox, InboxClosedError, Node

Output = tuple[str, dict[str, Any]]  # (key, message fields without the header)
# A tick that runs this late (ns) marks a stall of the service (`Health.stalls_ns`): long enough to
# matter (a fifth of the trajectory's staleness limit), short enough to see a scheduler's hiccup.
STALL_NS = 10_000_000
MAX_STALLS = 1000  # per health message: a health thread that cannot publish must not grow it


class ServiceCore(Protocol):
    name: str
    inputs: tuple[str, ...]  # key expressions (wildcards allowed) to subscribe to
    tick_hz: float | None  # call `tick` at this rate; None: never
    # Optional `stop(t_ns) -> list[Output]`: last outputs of a clean stop (the trajectory's holds).
    # Optional `latest_only: tuple[str, ...]`: input patterns of which only each key's newest
    # message matters (a measured position). What waits in such an inbox is taken at once, reduced
    # to the newest message per key: a burst costs one wake-up, not one per message.

    def handle(self, key: str, msg: Message, t_ns: int) -> list[Output]: ...

    def tick(self, t_ns: int) -> list[Output]: ...

    def health(self) -> dict[str, Any]:
        """Extra health: `{"counters": {...}, "state": "ok"|"degraded"|...}` (both optional)."""
        ...


class LatencyStats:
    """p50/p99 of recent latencies (µs), for `exo/health/<name>`."""

    def __init__(self, size: int = 2048) -> None:
        self._buf = np.zeros(size)
        self._n = 0

    def add(self, us: float) -> None:
        self._buf[self._n % len(self._buf)] = us
        self._n += 1

    def summary(self, prefix: str) -> dict[str, float]:
        if self._n == 0:
            return {}
        data = self._buf[: min(self._n, len(self._buf))]
        return {f"{prefix}_p50": float(np.percentile(data, 50)), f"{prefix}_p99": float(np.percentile(data, 99))}


def run_service(core: ServiceCore, cfg: Config, duration_s: float | None = None) -> int:
    """Run `core` as the process `core.name` until SIGINT/SIGTERM or `duration_s`. Returns 1 if an
    input reader ended while the service was running (its input would go unread: better restarted)."""
    with Node(core.name, cfg) as node:
        # One lock around the core AND its publishing: outputs leave in the order they were computed
        # (a period from the tick must not overtake the one from the command that replaced it).
        lock = threading.Lock()
        latency = LatencyStats()
        reader_failed = threading.Event()

        def publish(outputs: list[Output], t_ns: int) -> None:
            # Stamped with the time the core computed them for, as offline: an output held back
            # between its computation and its publication (the process descheduled, a stall) arrives
            # with its true age, and the bridge's age check refuses a setpoint made of old data.
            for key, fields in outputs:
                node.publisher(key).put(stamp_ns=t_ns, **fields)

        def handle(key: str, msg: Message) -> None:  # under the lock
            if node.stopping:
                return
            t_ns = now_ns()
            outputs = core.handle(key, msg, t_ns)
            publish(outputs, t_ns)
            if outputs:
                latency.add((now_ns() - msg.stamp_ns) / 1e3)

        def process(key: str, msg: Message) -> None:
            with lock:
                handle(key, msg)

        stalls: list[tuple[int, int]] = []  # since the last health message (under the lock)
        # Nothing runs the core until the service is up (its latched inputs taken, the collector
        # frozen, real-time entered): what arrives meanwhile waits in the inboxes and is handled in
        # order once it is, and the window is reported as a stall, which a re-run reproduces.
        lock.acquire()
        latest_only = tuple(getattr(core, "latest_only", ()))
        readers = [threading.Thread(target=_read_inbox, name=f"{core.name}-in{i}", daemon=True,
                                    args=(node, node.inbox(pattern), pattern in latest_only, process, reader_failed))
                   for i, pattern in enumerate(core.inputs)]
        subscribed_ns = now_ns()
        for reader in readers:
            reader.start()
            node.watchdog_checks.append(reader.is_alive)
        # A first health message ("starting") as soon as the inputs are subscribed: the recording
        # then shows from when the service heard its inputs (a re-run starts its core there).
        node.publish_health()
        latched = _latched(node, core)

        def health() -> dict[str, Any]:
            with lock:  # the core's counters change under it
                node.latency_us.update(latency.summary("input_to_output"))
                out = {**core.health(), "stalls_ns": stalls.copy()}
                stalls.clear()
                return out

        node.health_extra.append(health)
        ticker: threading.Thread | None = None

        def ready() -> None:
            nonlocal ticker
            for key, msg in latched:  # before what waited in the inboxes: a live message wins
                handle(key, msg)
            stalls.append((subscribed_ns, now_ns()))
            lock.release()
            if core.tick_hz:
                ticker = threading.Thread(target=_tick_loop, args=(core, node, lock, publish, stalls), daemon=True)
                ticker.start()
                node.watchdog_checks.append(ticker.is_alive)

        node.install_signal_handlers()
        node.log.info("service running", inputs=",".join(core.inputs), tick_hz=core.tick_hz or 0)
        node.run_until_stopped(duration_s, ready=ready)
        with lock:  # from here on no reader or tick touches the core or publishes
            node.stop()
            if hasattr(core, "stop"):
                t_ns = now_ns()
                publish(core.stop(t_ns), t_ns)
        if ticker is not None:
            ticker.join(1.0)
    return 1 if reader_failed.is_set() else 0  # the readers end with the session (InboxClosedError)


def run_core(core_class: Callable[[Config], ServiceCore], cfg: Config, duration_s: float | None = None) -> int:
    """`exo service NAME`: build the core (its model loaded) and run it; a model that cannot load
    (missing, corrupt, incompatible: `ModelLoadError`) refuses the start with one error line, exit 2."""
    log = get_logger(getattr(core_class, "name", "service"))
    try:
        core = core_class(cfg)
    except ModelLoadError as exc:
        log.error("cannot start", error=str(exc))
        return 2
    if core.name in cfg.models.__struct_fields__:  # a model service (the models' table names its file)
        log.info("model loaded", path=str(cfg.model_path(core.name)))  # type: ignore[arg-type]
    return run_service(core, cfg, duration_s)


def _latched(node: Node, core: ServiceCore) -> list[tuple[str, Message]]:
    """What a (re)started service takes from the router: the pilot's current command and profile
    and the gait period, those of keys.LATCHED it consumes (asked after its inboxes exist, so
    nothing falls between)."""
    found = []
    for key in (k for k in keys.LATCHED if any(matches(p, k) for p in core.inputs)):
        for sample_key, msg in node.latest(key):
            found.append((sample_key, msg))
            node.log.info("latched input taken", key=sample_key)
    return found


def _read_inbox(node: Node, inbox: Inbox, newest_only: bool, process, failed: threading.Event) -> None:
    while True:
        try:
            batch = inbox.take(newest_only)
        except InboxClosedError:
            if not node.stopping:
                failed.set()
                node.log.error("input reader ended while running: stopping for a restart", key=inbox.key)
                node.stop()
            return
        for key, msg in batch:
            try:
                process(key, msg)
            except Exception:
                node.count("errors:inputs")
                node.log.error("input failed", key=key, exc_info=True)


def note_stall(stalls: list[tuple[int, int]], due_ns: int, ran_ns: int) -> None:
    """A tick that ran `STALL_NS` after it was due is a stall, noted as (due, ran) (bounded)."""
    if ran_ns - due_ns >= STALL_NS and len(stalls) < MAX_STALLS:
        stalls.append((due_ns, ran_ns))


def _tick_loop(core: ServiceCore, node: Node, lock: threading.Lock, publish, stalls: list[tuple[int, int]]) -> None:
    """Absolute deadlines: the rate does not drift with the work done per tick. A tick that runs
    `STALL_NS` late (the core could not run: no CPU, or the lock held) is noted in `stalls`."""
    period_ns = int(1e9 / core.tick_hz)  # type: ignore[operator]
    deadline = time.monotonic_ns()
    while not node.stopping:
        deadline += period_ns
        due_ns = deadline
        delay = deadline - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        else:
            node.count("tick_overruns")
            deadline = time.monotonic_ns()  # fell behind: skip, don't burst
        try:
            with lock:
                if node.stopping:
                    return
                t_ns = now_ns()
                note_stall(stalls, due_ns, t_ns)
                publish(core.tick(t_ns), t_ns)
        except Exception:
            node.count("errors:tick")
            node.log.error("tick failed", exc_info=True)


def drive_offline(core: ServiceCore, messages: Iterable[tuple[int, str, Message]]) -> Iterator[tuple[int, str, dict]]:
    """Run a core on recorded `(t_ns, key, msg)` in time order, ticking at `core.tick_hz` in
    recorded time. Yields `(t_ns, key, fields)` outputs. Deterministic: no wall clock involved."""
    period_ns = int(1e9 / core.tick_hz) if core.tick_hz else None
    next_tick: int | None = None
    for t_ns, key, msg in messages:
        if period_ns is not None:
            next_tick = t_ns if next_tick is None else next_tick
            while next_tick <= t_ns:
                for out_key, fields in core.tick(next_tick):
                    yield next_tick, out_key, fields
                next_tick += period_ns
        if any(matches(p, key) for p in core.inputs):
            for out_key, fields in core.handle(key, msg, t_ns):
                yield t_ns, out_key, fields
