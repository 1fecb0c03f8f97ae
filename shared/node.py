"""The process runtime every exo process uses: one Zenoh session, typed publishers and subscribers,
liveliness, health reporting, fault publishing, and inboxes that keep model work off Zenoh's thread.

    with Node("phase", cfg) as node:
        pub = node.publisher(keys.gait_phase("left"))
        node.subscribe(keys.ALL_JOINT_STATES, on_state)   # on_state(msg: JointState, key: str)
        node.run_until_stopped()
"""

from __future__ import annotations

import collections
import contextlib
import gc
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext

from shared import keys, scheduling, sdnotify
from shared.config import Config
from shared.errors import ExoError
from shared.log import get_logger
from shared.messages import (
    Health,
    Message,
    PayloadError,
    decode,
    encode,
    message_type,
    now_ns,
)
from shared.zenoh_session import CONNECT_TIMEOUT_MS, open_session

# Log the first few malformed payloads of a key, then one in this many.
_MALFORMED_LOG_EVERY = 100


class RateMeter:
    """Messages per second over a sliding window."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_ns = int(window_s * 1e9)
        self._stamps: collections.deque[int] = collections.deque()

    def tick(self, t_ns: int) -> None:
        self._stamps.append(t_ns)

    def rate(self, t_ns: int) -> float:
        while self._stamps and self._stamps[0] < t_ns - self.window_ns:
            self._stamps.popleft()
        return len(self._stamps) / (self.window_ns / 1e9)


# Each message type declares how it travels (`Message.delivery`); here that becomes Zenoh's QoS.
# Only "urgent" events go out `express` (unbatched). The streams are batched by Zenoh: measured, the
# whole loop needs 13 % of a core less and its latency is as good (docs/benchmarks.md).
_STREAMS = ("stream", "control")


def delivery(cls: type[Message]) -> dict[str, Any]:
    kind = cls.delivery
    if kind in _STREAMS:
        priority = zenoh.Priority.REAL_TIME if kind == "control" else zenoh.Priority.INTERACTIVE_HIGH
        return {"congestion_control": zenoh.CongestionControl.DROP, "priority": priority, "express": False}
    priority = zenoh.Priority.REAL_TIME if kind == "urgent" else zenoh.Priority.DATA
    return {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": priority,
            "reliability": zenoh.Reliability.RELIABLE, "express": kind == "urgent"}


# Cache sizing (docs/recording.md, "Nothing lost"): the streams run at up to the control rate (the
# bridge's state_publish_hz, or every PCB frame where that is 0); events (period, trajectories, pilot,
# faults) were measured at <= 2.5 Hz per key, EVENT_HZ leaves room for bursts of faults.
EVENT_HZ = 10.0
MIN_CACHE = 16


def cache_samples(key: str, cfg: Config) -> int:
    """How many recent samples the publisher of `key` keeps for recovery; 0 = a plain publisher."""
    if cfg.record.cache_s <= 0 or key not in keys.RECOVERED:
        return 0
    cls = message_type(key)
    if cls is not None and cls.delivery in _STREAMS:
        rate = max(cfg.rates.control_hz, cfg.bridge.state_publish_hz or cfg.rates.sim_joint_hz)
    else:
        rate = EVENT_HZ
    return max(MIN_CACHE, int(cfg.record.cache_s * rate + 0.5))


# Samples numbered by the publisher (no heartbeat): a cache of numbered samples needs no timestamps.
_NUMBERED = zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None)


def declare_publisher(session: zenoh.Session, key: str, cls: type[Message], cached: int) -> Any:
    """A plain Zenoh publisher, or (`cached` > 0) an advanced one that keeps its last `cached` samples
    for the recorder's queries (`<key>/@adv/**`). The cache answers while holding a lock that `put`
    also takes: replies go out with DROP, so a slow recorder can never block the publisher, at the
    priority of the query (DATA), so that none is overtaken by the query's end."""
    if cached <= 0:
        return session.declare_publisher(key, **delivery(cls))
    replies = zenoh.ext.RepliesConfig(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA)
    return zenoh.ext.declare_advanced_publisher(
        session, key, **delivery(cls), cache=zenoh.ext.CacheConfig(cached, replies_config=replies),
        sample_miss_detection=_NUMBERED)


class TypedPublisher:
    """Publishes one message type on one key; fills the header and counts what it sent."""

    def __init__(self, node: Node, key: str) -> None:
        cls = message_type(key)
        if cls is None or any(c in key for c in "*$"):
            raise ValueError(f"{key!r} is not a concrete key of the contract")
        self.key, self.cls, self.node = key, cls, node
        self.cached = cache_samples(key, node.cfg)
        self._pub = declare_publisher(node.session, key, cls, self.cached)
        self._seq = 0
        self._lock = threading.Lock()
        self.rate = RateMeter()

    def put(self, stamp_ns: int | None = None, **fields: Any) -> Message:
        """Build, stamp, encode and publish a message; returns it.

        `stamp_ns` defaults to now; a measurement may carry the time it was taken instead (the bridge
        stamps a joint state with its CAN frame's arrival)."""
        with self._lock:
            seq, self._seq = self._seq, self._seq + 1
            stamp = now_ns() if stamp_ns is None else stamp_ns
            msg = self.cls(stamp_ns=stamp, source=self.node.name, seq=seq, **fields)
            self._pub.put(encode(msg))
        self.node.count(f"pub:{self.key}")
        self.rate.tick(msg.stamp_ns)
        return msg

    @property
    def sent(self) -> int:
        return self._seq

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches this key (the route exists); False on timeout. For
        short-lived publishers (e.g. `exo pilot`) that must not send one message into the void."""
        # Matching is a property of the key's routes: an advanced publisher (no matching status of
        # its own) asks through a plain one on the same key.
        probe = self._pub if not self.cached else self.node.session.declare_publisher(self.key)
        deadline = time.monotonic() + timeout_s
        try:
            while not probe.matching_status.matching:
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.01)
            return True
        finally:
            if probe is not self._pub:
                probe.undeclare()


def subscribed_type(key: str, cls: type[Message] | None) -> type[Message]:
    """The message type a subscription on `key` decodes: `cls`, else the contract's type of `key`."""
    found = cls or message_type(key)
    if found is None:
        raise ValueError(f"no message type for {key!r}; pass cls")
    return found


class InboxClosedError(ExoError):
    """The session of an inbox was closed: its reader should return."""


class Inbox:
    """The messages of one key expression, taken by a thread of the caller's own.

    Zenoh's receive thread only pushes the sample into a ring buffer (no Python, no GIL); `take`
    blocks the reader with the GIL released until a sample is there. A Python callback handing off
    to a worker queue costs one more GIL acquisition and thread wake-up per message, on the control
    path (docs/benchmarks.md, "Inboxes"). A full ring drops its oldest sample: such losses, like any
    other on the way, show as gaps in a publisher's `seq` and are counted as `lost:<key>` (per
    source and key; a lower seq is taken as a restarted publisher). `take(newest_only=True)` skips
    superseded samples without decoding them: there neither `lost:` nor `rx:` counts those.

    An inbox ends with its node's session (`take` raises InboxClosedError); it is never undeclared on
    its own, because zenoh-python aborts the process when a subscriber is undeclared while another
    thread waits in its `recv`.
    """

    def __init__(self, node: Node, key: str, capacity: int = 4096, cls: type[Message] | None = None) -> None:
        self.node, self.key = node, key
        self.cls = subscribed_type(key, cls)
        self._sub = node.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._last_seq: dict[tuple[str, str], int] = {}

    def take(self, newest_only: bool = False) -> list[tuple[str, Message]]:
        """Wait for the next message: `[(key, msg)]`. With `newest_only`, everything else already
        waiting comes along, reduced to the newest message per key (a measured position: only the
        latest matters, and a burst of them must not delay what waits behind)."""
        try:
            samples = [self._sub.recv()]
            if newest_only:
                while (more := self._sub.try_recv()) is not None:
                    samples.append(more)
        except zenoh.ZError as exc:
            raise InboxClosedError(self.key) from exc
        if newest_only:
            samples = list({str(x.key_expr): x for x in samples}.values())
        taken = []
        for sample in samples:
            key = str(sample.key_expr)
            msg = self.node.decode_sample(sample, self.cls)
            if msg is None:
                continue
            if not newest_only:
                self._count_gap(key, msg)
            taken.append((key, msg))
        return taken

    def _count_gap(self, key: str, msg: Message) -> None:
        last = self._last_seq.get((msg.source, key))
        self._last_seq[(msg.source, key)] = msg.seq
        if last is not None and msg.seq > last + 1:  # a lower seq: the publisher restarted
            self.node.count(f"lost:{key}", msg.seq - last - 1)


def freeze_startup_objects() -> None:
    """Start-up is over: modules, models and sessions live as long as the process. Moved out of the
    collector's reach (gc.freeze), a full collection no longer rescans them: with the phase and
    trajectory models loaded one took 4-6 ms, a stall the size of the whole latency budget, and ~0 ms
    frozen. Rare in steady state (none in 30 s of walking), so a guard for long runs."""
    gc.collect()
    gc.freeze()



def alive_names(session: Any, timeout_s: float = 1.0) -> set[str]:
    """The names of the processes whose liveliness token the router of `session` holds now."""
    return {str(r.ok.key_expr).rsplit("/", 1)[-1]
            for r in session.liveliness().get(keys.ALL_ALIVE, timeout=timeout_s) if r.ok}

class Node:
    """One exo process on the Zenoh network."""

    def __init__(self, name: str, cfg: Config, mode: str = "client", connect_timeout_ms: int | None = None) -> None:
        self.name, self.cfg = name, cfg
        self.log = get_logger(name)
        self.started_ns = now_ns()
        self.state = "starting"
        self.counters: collections.Counter[str] = collections.Counter()
        self._counter_lock = threading.Lock()
        self.latency_us: dict[str, float] = {}
        self.health_extra: list[Callable[[], dict[str, Any]]] = []
        # Checks that must all pass for the systemd watchdog to be pinged (e.g. input threads alive).
        self.watchdog_checks: list[Callable[[], bool]] = []
        self._stop = threading.Event()
        self._malformed: collections.Counter[str] = collections.Counter()
        self._rx_rates: dict[str, RateMeter] = {}
        self.session = open_session(cfg.zenoh, mode, connect_timeout_ms or CONNECT_TIMEOUT_MS,
                                    security=cfg.security, role=name, live_commands=cfg.live.allow_commands)
        self._token = self.session.liveliness().declare_token(keys.alive(name))
        self._subscribers: list[zenoh.Subscriber] = []
        self._publishers: dict[str, TypedPublisher] = {}
        self._publishers_lock = threading.Lock()
        self._health_pub = self.publisher(keys.health(name))
        self._fault_pub = self.publisher(keys.FAULT)
        self._health_thread: threading.Thread | None = None
        self.log.info("node started", mode=mode, endpoints=",".join(cfg.zenoh.connect))

    # -- counters ------------------------------------------------------------------------------
    def count(self, name: str, n: int = 1) -> None:
        with self._counter_lock:
            self.counters[name] += n

    # -- publishing ----------------------------------------------------------------------------
    def publisher(self, key: str) -> TypedPublisher:
        """The one publisher of `key` in this process (declared on first use, from any thread)."""
        with self._publishers_lock:
            if key not in self._publishers:
                self._publishers[key] = TypedPublisher(self, key)
            return self._publishers[key]

    def fault(
        self,
        code: str,
        message: str,
        severity: str = "warning",
        active: bool = True,
        leg: str | None = None,
        joint: str | None = None,
    ) -> None:
        self.count(f"fault:{code}")
        self._fault_pub.put(
            service=self.name, code=code, severity=severity, message=message, active=active, leg=leg, joint=joint
        )
        log = self.log.warning if active else self.log.info
        log("fault" if active else "fault cleared", code=code, severity=severity, detail=message)

    # -- subscribing ---------------------------------------------------------------------------
    def subscribe(self, key: str, callback: Callable[[Any, str], None], cls: type[Message] | None = None) -> None:
        """Call `callback(msg, key)` for every valid message on `key` (Zenoh's thread: keep it short).

        Malformed or schema-violating payloads are logged, counted (`malformed:<key>`) and dropped.
        """
        cls = subscribed_type(key, cls)

        def handler(sample: zenoh.Sample) -> None:
            sample_key = str(sample.key_expr)
            msg = self.decode_sample(sample, cls)
            if msg is None:
                return
            try:
                callback(msg, sample_key)
            except Exception:
                self.count(f"errors:callback:{sample_key}")
                self.log.error("callback failed", key=sample_key, exc_info=True)

        self._subscribers.append(self.session.declare_subscriber(key, handler))

    def inbox(self, key: str, capacity: int = 4096, cls: type[Message] | None = None) -> Inbox:
        """Messages on `key` for a thread of the caller's (see `Inbox`)."""
        return Inbox(self, key, capacity, cls)

    def decode_sample(self, sample: zenoh.Sample, cls: type[Message]) -> Message | None:
        """The typed message of a sample, counted as `rx:<key>`; None (logged, counted
        `malformed:<key>`) for a payload that violates the schema."""
        key = str(sample.key_expr)
        try:
            msg = decode(cls, sample.payload.to_bytes())
        except PayloadError as exc:
            self._reject(key, exc)
            return None
        self.count(f"rx:{key}")
        return msg

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        """The names of the processes whose liveliness token the router holds now."""
        return alive_names(self.session, timeout_s)

    def latest(self, key: str, cls: type[Message] | None = None, timeout_s: float = 1.0) -> list[tuple[str, Message]]:
        """The router's newest message of each latched key matching `key` (keys.LATCHED), for a
        process that starts after it was published; [] when there is none or no answer in time."""
        out = []
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is None:
                continue
            sample_key = str(reply.ok.key_expr)
            msg = self.decode_sample(reply.ok, subscribed_type(sample_key, cls))
            if msg is not None:
                out.append((sample_key, msg))
        return out

    def subscribe_raw(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        """Undecoded samples (the recorder and `exo status` want the bytes)."""
        self._subscribers.append(self.session.declare_subscriber(key, callback))

    def _reject(self, key: str, exc: Exception) -> None:
        self._malformed[key] += 1
        self.count(f"malformed:{key}")
        n = self._malformed[key]
        if n <= 3 or n % _MALFORMED_LOG_EVERY == 0:
            self.log.warning("malformed payload dropped", key=key, count=n, error=str(exc)[:200])

    # -- health --------------------------------------------------------------------------------
    def health_message(self) -> dict[str, Any]:
        t = now_ns()
        with self._counter_lock:
            counters = dict(self.counters)
        extra: dict[str, Any] = {}
        for fn in self.health_extra:
            extra.update(fn())
        counters.update({k: int(v) for k, v in extra.pop("counters", {}).items()})
        with self._publishers_lock:
            publishers = list(self._publishers.items())
        rates = {k: p.rate.rate(t) for k, p in publishers if k != keys.health(self.name)}
        state = extra.pop("state", self.state)
        return {
            "service": self.name,
            # The final health is always "stopping", whatever the core last said: the recorder waits
            # for it as the process's last words (recorder.Recorder.drain).
            "state": "stopping" if self.state == "stopping" else state,
            "uptime_s": (t - self.started_ns) / 1e9,
            "rate_hz": rates,
            "latency_us": dict(self.latency_us),
            "counters": counters,
            "stalls_ns": extra.pop("stalls_ns", []),
        }

    def publish_health(self) -> Health:
        return self._health_pub.put(**self.health_message())  # type: ignore[return-value]

    def start_health(self) -> None:
        period = 1.0 / self.cfg.rates.health_hz

        def loop() -> None:
            while not self._stop.wait(period):
                try:
                    self.publish_health()
                except Exception:
                    self.log.error("health publish failed", exc_info=True)

        self._health_thread = threading.Thread(target=loop, name=f"{self.name}-health", daemon=True)
        self._health_thread.start()

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        self._stop.set()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM end `run_until_stopped` cleanly (main thread only)."""

        def handle(signum: int, _frame: Any) -> None:
            self.log.info("signal received", signal=signal.Signals(signum).name)
            self.stop()

        signal.signal(signal.SIGINT, handle)
        signal.signal(signal.SIGTERM, handle)

    def run_until_stopped(self, duration_s: float | None = None, tick: Callable[[], None] | None = None,
                          tick_s: float = 0.5, ready: Callable[[], None] | None = None) -> None:
        """Block the main thread until stopped (signal or `stop()`), optionally for a fixed time;
        `ready()` is called once start-up is over (the collector frozen, real-time entered).

        Tells systemd READY=1 on entry (artifacts are loaded by then) and pings its watchdog from
        this loop while every `watchdog_checks` passes, so a hung process gets restarted.
        """
        self.state = "ok"
        self.start_health()
        freeze_startup_objects()
        self._enter_realtime()
        if ready is not None:
            ready()
        sdnotify.notify("READY=1")
        ping_s = sdnotify.watchdog_interval_s()
        if ping_s is not None:
            tick_s = min(tick_s, ping_s)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while not self._stop.is_set():
            if ping_s is not None and all(check() for check in self.watchdog_checks):
                sdnotify.notify("WATCHDOG=1")
            timeout = tick_s if deadline is None else max(0.0, min(tick_s, deadline - time.monotonic()))
            if self._stop.wait(timeout):
                break
            if tick is not None:
                tick()
            if deadline is not None and time.monotonic() >= deadline:
                break
        sdnotify.notify("STOPPING=1")

    def _enter_realtime(self) -> None:
        """Start-up is over: a control-path process turns real-time now (shared/scheduling.py)."""
        policy = scheduling.enter_realtime(self.name, self.cfg.scheduling.realtime_priority)
        if policy.startswith("refused"):
            self.log.warning("real-time scheduling refused (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO):"
                             " nice level only", reason=policy)
        elif policy != "normal":
            self.log.info("real-time scheduling", policy=policy)

    def close(self) -> None:
        self._stop.set()
        self.state = "stopping"
        # The final health must be the last: a periodic one still in flight would go out after the
        # final counters were read, and the recording would hold one more than they say.
        if self._health_thread is not None and self._health_thread is not threading.current_thread():
            self._health_thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.publish_health()  # final counters, so recordings can be checked against them
        for sub in self._subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()
        with contextlib.suppress(Exception):
            self._token.undeclare()
        self.session.close()
        self.log.info("node stopped")

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
