"""The CAN bridge: the only process on the CAN bus, the last line of defence before the motors.

A shell around `bridge_can.core.BridgeCore` (every decision: checks, holds, the e-stop latch, PCB
conditions): this module owns the bus, python-can's Notifier, reconnects, the e-stop line and
sending, and executes the core's actions. Threads: the Notifier receives frames and publishes joint
states straight from its listener (no queue: CAN → Zenoh latency); Zenoh's callback thread hands
setpoints and commands to the core; a 100 Hz watchdog timer ticks it; a reconnect thread reopens a
failed bus with backoff. One lock around the core and its sending keeps rolling counters sequential.

The calibration stored with the pilot (`exo calibrate`, bridge_can/calibration.py) is read once, at
start, and given to the core (docs/calibration.md).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import can

from bridge_can import protocol
from bridge_can.bus import open_bus, tx_queue_full
from bridge_can.core import WATCHDOG_HZ, Action, BridgeCore, Publish, Report, Send, calibration_offsets
from bridge_can.protocol import FrameKind
from bridge_can.timer import PeriodicTimer
from shared import keys
from shared.config import Config
from shared.estop_line import EstopLine, socket_path
from shared.messages import RawCanFrame, WalkCommand, now_ns
from shared.node import Node
from shared.pilot_state import PilotStateError, read_calibration
from shared.service import LatencyStats

# Kernel receive stamps (socketcan, udp_multicast) are wall-clock seconds. Within this age they are
# trusted; outside it the interface uses another time base (some adapters count from power-on).
KERNEL_STAMP_WINDOW_S = (-1.0, 60.0)


def arrival_ns(msg: can.Message) -> int:
    """When the frame reached this host, on the monotonic clock of the message contract.

    A frame read late (the bridge descheduled, a backlog in the socket) keeps the time it arrived, so
    its joint state ages honestly: the services see it as old, and latency figures include the wait."""
    now = now_ns()
    age_s = time.time() - msg.timestamp
    if KERNEL_STAMP_WINDOW_S[0] < age_s < KERNEL_STAMP_WINDOW_S[1]:
        return now - max(0, int(age_s * 1e9))
    return now


class FrameBatch:
    """Raw frames of one direction, published as one `CanFrames` message per watchdog cycle."""

    MAX_FRAMES = 4096  # 40 ms of a saturated 1 Mbit/s bus; beyond it frames are counted, not kept

    def __init__(self, pub: Any) -> None:
        self.pub = pub
        self._frames: list[RawCanFrame] = []
        self._dropped = 0
        self._lock = threading.Lock()

    def add(self, msg: can.Message, name: str | None, t_ns: int) -> None:
        frame = protocol.to_raw(msg, t_ns, name)
        with self._lock:
            if len(self._frames) < self.MAX_FRAMES:
                self._frames.append(frame)
            else:
                self._dropped += 1

    def flush(self) -> None:
        with self._lock:
            frames, dropped = self._frames, self._dropped
            self._frames, self._dropped = [], 0
        if frames or dropped:
            self.pub.put(frames=frames, dropped=dropped)


class BridgeListener(can.Listener):
    """Thin: hands every received frame to the bridge (Notifier thread)."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self.bridge.on_frame(msg)
        except Exception:  # a bug here must not look like a bus error to the Notifier
            self.bridge.node.count("rx_errors")
            self.bridge.log.error("frame handling failed", exc_info=True)

    def on_error(self, exc: Exception) -> bool:  # type: ignore[override]
        self.bridge.on_bus_error(exc)
        time.sleep(0.01)  # a dead bus raises at once: do not spin until the reconnect thread takes over
        return True


class Bridge:
    def __init__(self, node: Node, cfg: Config) -> None:
        self.node, self.cfg = node, cfg
        self.log = node.log
        self.calibration, self.calibration_error = self._read_calibration(cfg)
        self.core = BridgeCore(cfg, now_ns(), calibration_offsets(self.calibration))
        self._lock = threading.RLock()
        self._estop_line: EstopLine | None = None
        self._tx_queue_full = False  # a `can_tx_queue_full` fault is active
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._bus_down = threading.Event()
        self._closing = threading.Event()
        self._reconnect_thread = threading.Thread(target=self._reconnect_loop, name="bridge-reconnect", daemon=True)
        self._frame_batches = {keys.CAN_RX: FrameBatch(node.publisher(keys.CAN_RX)),
                               keys.CAN_TX: FrameBatch(node.publisher(keys.CAN_TX))}
        for lj in keys.ALL_JOINTS:
            node.publisher(keys.joint_state(*lj))  # declared now: the first state goes out at once
        self._state_latency = LatencyStats()  # CAN frame arrival → its joint state published
        self._watchdog = PeriodicTimer(1.0 / WATCHDOG_HZ, self.watchdog_tick, "bridge-watchdog")
        node.health_extra.append(self._health)
        if hasattr(node, "watchdog_checks"):
            node.watchdog_checks.append(lambda: self._watchdog.alive)

    @staticmethod
    def _read_calibration(cfg: Config) -> tuple[dict | None, str | None]:
        """(calibration, why it is not trusted): read once, so the frame never changes under the services."""
        try:
            return read_calibration(cfg), None
        except PilotStateError as exc:
            return None, str(exc)

    # -- executing the core's actions (callers hold self._lock) ------------------------------------
    def _execute(self, actions: list[Action]) -> None:
        for action in actions:
            if isinstance(action, Send):
                if self._send(action.frame):
                    self.core.sent(action, now_ns())
            elif isinstance(action, Publish):
                self.node.publisher(action.key).put(**action.fields)
            elif isinstance(action, Report):
                self.node.fault(action.code, action.message, severity=action.severity, active=action.active,
                                leg=action.leg, joint=action.joint)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> Bridge:
        node = self.node
        if self.calibration_error is not None:
            node.fault("calibration_invalid", f"{self.calibration_error}: not applied, encoders taken as the "
                       "models' convention (no offsets); `exo calibrate` stores a new one", severity="warning")
        elif self.calibration is not None:
            self.log.info("calibration applied", source=self.calibration["source"],
                          calibrated_at=self.calibration["calibrated_at"], **self.calibration["zero_offset_deg"])
        node.subscribe(keys.ALL_JOINT_SETPOINTS, self.on_setpoint)
        node.subscribe(keys.PILOT_COMMAND, self.on_command)
        if not self._connect():
            self._set_bus_down()
            self.node.fault("bus_error", f"cannot open CAN bus {self.cfg.can.interface}:{self.cfg.can.channel}, "
                            "retrying", severity="hold")
        self._reconnect_thread.start()
        self._watchdog.start()
        self._open_estop_line()
        # A bridge restarted during an e-stop latches it again (the router keeps the last command).
        if hasattr(node, "latest"):
            for _key, cmd in node.latest(keys.PILOT_COMMAND):
                if cmd.mode == "estop":
                    self.on_command(cmd, keys.PILOT_COMMAND)
        return self

    def _open_estop_line(self) -> None:
        path = socket_path(self.cfg.bridge.estop_socket, self.cfg.zenoh.connect)
        try:
            self._estop_line = EstopLine(path, self._on_line_estop, self._on_line_other).start()
        except OSError as exc:  # the Zenoh command still stops; the line is the fast way
            self.node.fault("estop_line_unavailable", f"cannot open the e-stop line {path}: {exc.strerror or exc}; "
                            "`exo pilot command --mode estop` goes over Zenoh only", severity="warning")

    def _on_line_estop(self) -> None:
        self.node.count("estop_line")
        self.on_command(WalkCommand(stamp_ns=now_ns(), source="estop-line", seq=0, mode="estop", speed_m_s=0.0),
                        keys.PILOT_COMMAND)

    def _on_line_other(self, data: bytes) -> None:
        self.node.count("estop_line_rejected")  # only a stop is taken on this line, never a release

    def stop(self) -> None:
        """Last words: a hold for every joint whose position is known, then release the bus."""
        if self._estop_line is not None:
            self._estop_line.close()
        with self._lock:
            self._execute(self.core.stop(now_ns()))
        self._closing.set()
        self._watchdog.stop()
        for batch in self._frame_batches.values():
            batch.flush()
        self._bus_down.set()  # wakes the reconnect thread, which exits
        self._reconnect_thread.join(2.0)
        self._close_bus()

    def _connect(self) -> bool:
        try:
            # Only the kinds handled here: in the kernel on socketcan, so foreign frames never wake us.
            bus = open_bus(self.cfg.can, protocol.receive_filters(FrameKind.STATE, FrameKind.HEARTBEAT))
        except (can.CanError, OSError, ValueError) as exc:
            self.log.warning("bus open failed", interface=self.cfg.can.interface, channel=self.cfg.can.channel,
                             error=str(exc))
            self.node.count("bus_open_failures")
            return False
        self.bus = bus
        self._notifier = can.Notifier(bus, [BridgeListener(self)], timeout=0.1)
        self.log.info("bus open", interface=self.cfg.can.interface, channel=self.cfg.can.channel)
        return True

    def _close_bus(self) -> None:
        notifier, bus = self._notifier, self.bus
        self._notifier, self.bus = None, None
        if notifier is not None:
            notifier.stop(timeout=1.0)
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as exc:  # a broken bus may fail to close; it is dropped either way
                self.log.warning("bus shutdown failed", error=str(exc))

    def _set_bus_down(self) -> None:
        with self._lock:
            self._bus_down.set()
            self.core.bus_up = False

    def on_bus_error(self, exc: Exception) -> None:
        if self._closing.is_set() or self._bus_down.is_set():
            return
        self.node.count("bus_errors")
        self._set_bus_down()
        self.node.fault("bus_error", f"CAN bus failed, reconnecting: {exc}", severity="hold")

    def _reconnect_loop(self) -> None:
        """Reopen a failed bus with the configured backoff, forever; the watchdog keeps running."""
        backoff = self.cfg.bridge.reconnect_backoff_s or [1.0]
        while not self._closing.is_set():
            self._bus_down.wait()
            if self._closing.is_set():
                return
            self._close_bus()
            for attempt in range(1_000_000_000):
                delay = backoff[min(attempt, len(backoff) - 1)]
                if self._closing.wait(delay):
                    return
                if self._connect():
                    break
            self.node.count("reconnects")
            with self._lock:
                self._bus_down.clear()
                self.core.bus_up = True
            self.node.fault("bus_error", "CAN bus reopened", severity="hold", active=False)

    # -- inputs ------------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        """Notifier thread."""
        t0 = arrival_ns(msg)
        with self._lock:
            actions, name, record = self.core.on_frame(msg, t0)
            self._execute(actions)
        if any(isinstance(a, Publish) for a in actions):
            self._state_latency.add((now_ns() - t0) / 1e3)
        if record:
            self._frame_batches[keys.CAN_RX].add(msg, name, t0)

    def on_setpoint(self, sp: Any, key: str) -> None:
        """Zenoh's callback thread."""
        with self._lock:
            self._execute(self.core.on_setpoint(sp, key, now_ns()))

    def on_command(self, cmd: WalkCommand, _key: str) -> None:
        with self._lock:
            self._execute(self.core.on_command(cmd, now_ns()))

    def leg_held(self, leg: str) -> bool:
        return self.core.leg_held(leg)  # type: ignore[arg-type]

    # -- sending (callers hold self._lock) ---------------------------------------------------------
    def _send(self, msg: can.Message) -> bool:
        bus = self.bus
        if bus is None or self._bus_down.is_set():
            self.node.count("tx_bus_down")
            return False
        try:
            bus.send(msg, timeout=0.01)
        except (can.CanError, OSError) as exc:
            if tx_queue_full(exc):  # dropped, never queued for later: it would go out stale or reordered
                self._on_tx_queue_full(exc)
            else:
                self.on_bus_error(exc)
            return False
        if self._tx_queue_full:
            self._tx_queue_full = False
            self.node.fault("can_tx_queue_full", "CAN transmit queue accepts frames again", severity="warning",
                            active=False)
        self._frame_batches[keys.CAN_TX].add(msg, protocol.frame_name(msg.arbitration_id), now_ns())
        return True

    def _on_tx_queue_full(self, exc: Exception) -> None:
        self.node.count("tx_queue_full")
        if not self._tx_queue_full:
            self._tx_queue_full = True
            self.node.fault("can_tx_queue_full", f"CAN transmit queue full, frames dropped: {exc}",
                            severity="warning")

    # -- watchdog (timer thread) -------------------------------------------------------------------
    def watchdog_tick(self) -> None:
        with self._lock:
            self._execute(self.core.tick(now_ns()))
        for batch in self._frame_batches.values():
            batch.flush()

    # -- health ----------------------------------------------------------------------------------
    def _health(self) -> dict[str, Any]:
        with self._lock:
            core = self.core.health()
            self.node.latency_us.update(self._state_latency.summary("can_to_state"))
            self.node.latency_us.update(self.core.e2e.summary("can_to_setpoint"))
        core["counters"].update({"watchdog_overruns": self._watchdog.overruns,
                                 "calibrated": int(self.calibration is not None)})
        return {**core, "stalls_ns": self._watchdog.take_stalls()}


def run(cfg: Config, duration_s: float | None = None) -> int:
    with Node("bridge", cfg) as node:
        node.install_signal_handlers()
        bridge = Bridge(node, cfg).start()
        try:
            node.run_until_stopped(duration_s)
        finally:
            bridge.stop()
    return 0
