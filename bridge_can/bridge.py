"""The CAN bridge: the only process on the CAN bus, the last line of defence before the motors.

Threads: python-can's Notifier receives frames and publishes joint states straight from its listener
(no queue: CAN → Zenoh latency); Zenoh's callback thread checks and sends setpoints; a 100 Hz
watchdog timer commands holds; a reconnect thread reopens a failed bus with backoff. One lock
orders everything that sends, so rolling counters stay sequential.

Frames: the bus carries the encoders' readings, Zenoh the models' convention. The calibration stored
with the pilot (`exo calibrate`, bridge_can/calibration.py) is read once, at start: states go out as
encoder − offset, setpoints come in as model angles and go on the bus as model + offset. Everything
inside the bridge (limits, steps, holds) is in the encoders' frame: the configured limits are the
mechanism's, and a calibration never moves them (docs/calibration.md).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from bridge_can import protocol
from bridge_can.bus import open_bus, tx_queue_full
from bridge_can.protocol import FrameError, FrameKind, UnsafeSetpointError
from bridge_can.safety import (
    CLAMPED,
    NONFINITE,
    STALE,
    STEP_LIMITED,
    STEP_WINDOW_S,
    check_setpoint,
    hold_position,
)
from bridge_can.timer import PeriodicTimer
from shared import keys
from shared.config import Config, JointLimits
from shared.estop_line import EstopLine, socket_path
from shared.keys import JointName, Leg
from shared.messages import STATUS_FAULT_MASK, JointSetpoint, RawCanFrame, WalkCommand, now_ns
from shared.node import Node
from shared.pilot_state import PilotStateError, read_calibration

WATCHDOG_HZ = 100.0
STOP_REPEAT_S = 0.1  # a latched e-stop is repeated, so a PCB that missed or rebooted gets it
_OWN_KINDS = (FrameKind.SETPOINT, FrameKind.STOP)  # udp_multicast echoes our own frames: skip them

# Per-node conditions that hold the node's whole leg (fault codes on exo/fault, severity "hold").
PCB_SILENT = "pcb_silent"
COUNTER_ERROR = "counter_error"
FRAME_ERROR = "frame_error"
PCB_STATUS = "pcb_status"
EVENT_CONDITIONS = (COUNTER_ERROR, FRAME_ERROR)  # clear after a quiet heartbeat timeout


@dataclass
class JointChannel:
    leg: Leg
    joint: JointName
    node: int
    limits: JointLimits
    offset_rad: float = 0.0  # encoder = model + offset (the calibration applied since start)
    measured_rad: float | None = None  # encoder frame, like every position below
    last_state_ns: int = 0
    next_publish_ns: int = 0  # the next state-publication deadline (a grid at state_publish_hz)
    published_status: int = 0
    last_heartbeat_ns: int = 0
    rx_counter: int | None = None
    last_commanded_rad: float | None = None
    last_commanded_ns: int = 0  # when the last setpoint frame was sent
    last_setpoint_ns: int = 0  # arrival of the last valid setpoint
    last_setpoint_mode: str = "track"  # a stream that ends on "hold" ended on purpose (clean stop)
    holding: bool = True
    hold_rad: float | None = None
    tx_counter: int = 0
    status: int = 0
    heartbeat_fault: bool = False
    conditions: dict[str, int] = field(default_factory=dict)  # code → ns of its last occurrence
    setpoint_faults: set[str] = field(default_factory=set)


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


STARTUP_GRACE_S = 1.0  # see Bridge.__init__


class FrameBatch:
    """Raw frames of one direction, published as one `CanFrames` message per watchdog cycle."""

    MAX_FRAMES = 4096  # 40 ms of a saturated 1 Mbit/s bus; beyond it frames are counted, not kept

    def __init__(self, pub: Any) -> None:
        self.pub = pub
        self._frames: list[RawCanFrame] = []
        self._dropped = 0
        self._lock = threading.Lock()

    def add(self, msg: can.Message, name: str | None, t_ns: int) -> None:
        frame = RawCanFrame(t_ns=t_ns, arbitration_id=msg.arbitration_id, data_hex=bytes(msg.data).hex(),
                            dlc=msg.dlc, is_extended=msg.is_extended_id, is_error=msg.is_error_frame, name=name)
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
        self.channels: dict[tuple[Leg, JointName], JointChannel] = {}
        self.by_node: dict[int, JointChannel] = {}
        self.calibration, self.calibration_error = self._read_calibration(cfg)
        offsets = self.calibration["zero_offset_deg"] if self.calibration else {}
        for leg, joint in keys.ALL_JOINTS:
            lim = cfg.limits(joint)
            ch = JointChannel(leg, joint, lim.node_id(leg), lim, math.radians(offsets.get(f"{leg}_{joint}", 0.0)))
            self.channels[(leg, joint)] = ch
            self.by_node[ch.node] = ch
        self._lock = threading.RLock()
        self.estop_latched = False
        self._estop_line: EstopLine | None = None
        self._stop_counter = 0
        self._last_stop_sent = 0.0
        self._tx_queue_full = False  # a `can_tx_queue_full` fault is active
        self._leg_faulted: dict[Leg, bool] = dict.fromkeys(keys.LEGS, False)
        self.bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._bus_down = threading.Event()
        self._closing = threading.Event()
        self._reconnect_thread = threading.Thread(target=self._reconnect_loop, name="bridge-reconnect", daemon=True)
        self._state_pubs = {lj: node.publisher(keys.joint_state(*lj)) for lj in keys.ALL_JOINTS}
        self._frame_batches = {keys.CAN_RX: FrameBatch(node.publisher(keys.CAN_RX)),
                               keys.CAN_TX: FrameBatch(node.publisher(keys.CAN_TX))}
        self._latency_ns: collections.deque[int] = collections.deque(maxlen=2000)
        hz = cfg.bridge.state_publish_hz
        self._publish_interval_ns = int(1e9 / hz) if hz > 0 else 0
        # CAN state frame arrival → the setpoint computed from it sent (via phase and trajectory).
        self._e2e_ns: collections.deque[int] = collections.deque(maxlen=2000)
        # A PCB gets STARTUP_GRACE_S to appear before it counts as silent (the PCBs, or a restarted
        # bridge's bus, may come up a moment after the bridge); once heard, the heartbeat timeout holds.
        started = now_ns()
        appear_by = started + max(int(STARTUP_GRACE_S * 1e9 - cfg.bridge.heartbeat_timeout_ms * 1e6), 0)
        for ch in self.channels.values():
            ch.last_state_ns = ch.last_heartbeat_ns = appear_by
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
            self._bus_down.set()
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
            if not self.estop_latched:
                for ch in self.channels.values():
                    self._enter_hold(ch, now_ns())
                    self._send_hold(ch)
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

    def on_bus_error(self, exc: Exception) -> None:
        if self._closing.is_set() or self._bus_down.is_set():
            return
        self.node.count("bus_errors")
        self._bus_down.set()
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
            self.node.fault("bus_error", "CAN bus reopened", severity="hold", active=False)

    # -- CAN → Zenoh (Notifier thread) -------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        t0 = arrival_ns(msg)
        found = protocol.classify(msg.arbitration_id)
        if found is not None and found[0] in _OWN_KINDS and not msg.is_error_frame:
            return  # our own frame, echoed (sent frames are recorded when sent)
        try:
            frame = protocol.decode(msg)
        except FrameError as exc:
            self._on_bad_frame(msg, found, exc, t0)
            return
        self.node.count("frames_in")
        ch = self.by_node.get(frame.node)
        if ch is None:
            self.node.count("unknown_node")
        elif frame.kind is FrameKind.STATE:
            self._on_state(ch, frame.signals, t0)
        else:
            self._on_heartbeat(ch, frame.signals, t0)
        self._frame_batches[keys.CAN_RX].add(msg, frame.name, t0)

    def _on_state(self, ch: JointChannel, s: dict[str, float], t0: int) -> None:
        counter, status = int(s["counter"]), int(s["status"])
        with self._lock:
            if ch.rx_counter is not None and counter != (ch.rx_counter + 1) % protocol.COUNTER_MODULO:
                self.node.count("counter_errors")
                self._raise(ch, COUNTER_ERROR, t0, f"counter {ch.rx_counter} → {counter}")
            ch.rx_counter = counter
            ch.measured_rad, ch.last_state_ns, ch.status = s["position"], t0, status
            self._set_status_condition(ch, t0)
        if t0 < ch.next_publish_ns and status == ch.published_status:
            self.node.count("states_decimated")
            return
        # The first frame at or after each deadline goes out at once: exactly the configured rate on
        # average, and no frame waits.
        ch.next_publish_ns += self._publish_interval_ns
        if ch.next_publish_ns <= t0:
            ch.next_publish_ns = t0 + self._publish_interval_ns
        ch.published_status = status
        self._state_pubs[(ch.leg, ch.joint)].put(
            stamp_ns=t0, leg=ch.leg, joint=ch.joint, position_rad=s["position"] - ch.offset_rad,
            velocity_rad_s=s["velocity"],
            status=status, counter=counter,
        )
        self._latency_ns.append(now_ns() - t0)

    def _on_heartbeat(self, ch: JointChannel, s: dict[str, float], t0: int) -> None:
        with self._lock:
            ch.last_heartbeat_ns = t0
            ch.heartbeat_fault = int(s["pcb_state"]) == protocol.PCB_STATES["fault"]
            self._set_status_condition(ch, t0)

    def _on_bad_frame(self, msg: can.Message, found: tuple[FrameKind, int] | None, exc: FrameError,
                      t0: int) -> None:
        self.node.count("dropped")
        self.node.count(f"dropped:{exc.reason}")
        if found is not None and found[0] in _OWN_KINDS:
            return
        ch = self.by_node.get(found[1]) if found else None
        if ch is not None:
            with self._lock:
                self._raise(ch, FRAME_ERROR, t0, str(exc))
        self._frame_batches[keys.CAN_RX].add(msg, None, t0)

    # -- leg conditions --------------------------------------------------------------------------
    def _raise(self, ch: JointChannel, code: str, t: int, detail: str) -> None:
        first = code not in ch.conditions
        ch.conditions[code] = t
        if first:
            self.node.fault(code, f"node {ch.node} ({ch.leg} {ch.joint}): {detail}", severity="hold",
                            leg=ch.leg, joint=ch.joint)
            self._update_leg(ch.leg, t)

    def _clear(self, ch: JointChannel, code: str, t: int) -> None:
        if ch.conditions.pop(code, None) is not None:
            self.node.fault(code, f"node {ch.node} ({ch.leg} {ch.joint}): cleared", severity="hold", active=False,
                            leg=ch.leg, joint=ch.joint)
            self._update_leg(ch.leg, t)

    def _set_status_condition(self, ch: JointChannel, t: int) -> None:
        if ch.status & STATUS_FAULT_MASK or ch.heartbeat_fault:
            self._raise(ch, PCB_STATUS, t, f"status 0x{ch.status:02x}, heartbeat fault {ch.heartbeat_fault}")
        elif PCB_STATUS in ch.conditions:
            self._clear(ch, PCB_STATUS, t)

    def _update_leg(self, leg: Leg, t: int) -> None:
        faulted = any(ch.conditions for ch in self.channels.values() if ch.leg == leg)
        if faulted and not self._leg_faulted[leg]:
            for ch in self.channels.values():
                if ch.leg == leg:
                    self._enter_hold(ch, t)
        self._leg_faulted[leg] = faulted

    def leg_held(self, leg: Leg) -> bool:
        return self._leg_faulted[leg] or self._bus_down.is_set()

    # -- Zenoh → CAN (Zenoh callback thread) -------------------------------------------------------
    def on_setpoint(self, sp: JointSetpoint, key: str) -> None:
        t = now_ns()
        ch = self.channels.get((sp.leg, sp.joint))
        if ch is None or keys.joint_setpoint(sp.leg, sp.joint) != key:
            self.node.count("rejected")
            return
        with self._lock:
            commanded = ch.last_commanded_rad is not None
            reference = ch.last_commanded_rad if commanded else ch.measured_rad
            # From the measured position (nothing sent yet), the joint may have moved since its state.
            since_last_s = (t - ch.last_commanded_ns) / 1e9 if commanded else STEP_WINDOW_S
            # Into the encoders' frame first: every check below is against the mechanism's limits.
            verdict = check_setpoint(sp.position_rad + ch.offset_rad, sp.velocity_rad_s, sp.stamp_ns, t, reference,
                                     ch.limits, self.cfg.bridge, since_last_s)
            self._setpoint_faults(ch, verdict.reasons, sp)
            if not verdict.send:
                return
            ch.last_setpoint_ns, ch.last_setpoint_mode = t, sp.mode
            if self.estop_latched or self.leg_held(ch.leg):
                self.node.count("suppressed")
                return
            if reference is None:  # position never measured: a step from it cannot be bounded
                self.node.count("no_position")
                return
            if ch.holding:
                ch.holding = False
                if "timeout" in ch.setpoint_faults:
                    ch.setpoint_faults.discard("timeout")
                    self.node.fault("setpoint_timeout", f"{ch.leg} {ch.joint}: setpoints resumed", severity="hold",
                                    active=False, leg=ch.leg, joint=ch.joint)
            if self._send_setpoint(ch, verdict.position_rad, verdict.velocity_rad_s, sp.mode):
                self.node.count("setpoints_sent")
                if sp.input_stamp_ns is not None:
                    self._e2e_ns.append(now_ns() - sp.input_stamp_ns)

    def _setpoint_faults(self, ch: JointChannel, reasons: list[str], sp: JointSetpoint) -> None:
        for reason, counter in ((NONFINITE, "rejected"), (STALE, "stale"), (CLAMPED, "clamped"),
                                (STEP_LIMITED, "step_limited")):
            code = f"setpoint_{reason}"
            if reason in reasons:
                self.node.count(counter)
                if code not in ch.setpoint_faults:
                    ch.setpoint_faults.add(code)
                    self.node.fault(code, f"{ch.leg} {ch.joint}: setpoint {sp.position_rad!r} rad, "
                                    f"{sp.velocity_rad_s!r} rad/s ({reason})", severity="warning",
                                    leg=ch.leg, joint=ch.joint)
            elif code in ch.setpoint_faults and (reason in (CLAMPED, STEP_LIMITED) or not reasons):
                ch.setpoint_faults.discard(code)
                self.node.fault(code, f"{ch.leg} {ch.joint}: setpoints valid again", severity="warning",
                                active=False, leg=ch.leg, joint=ch.joint)

    def on_command(self, cmd: WalkCommand, _key: str) -> None:
        with self._lock:
            if cmd.mode == "estop":
                if not self.estop_latched:
                    self.estop_latched = True
                    self._send_stop("stop")
                    self.node.fault("estop", f"e-stop ({cmd.source}): stop frame broadcast, latched until a stand"
                                    " command", severity="stop")
                else:
                    self._send_stop("stop")
            elif cmd.mode == "stand" and self.estop_latched:
                self.estop_latched = False
                t = now_ns()
                for ch in self.channels.values():
                    self._enter_hold(ch, t)
                    ch.last_setpoint_ns = 0
                self._send_stop("release")
                self.node.fault("estop", "e-stop released by a stand command; joints held", severity="stop",
                                active=False)
            elif self.estop_latched:
                self.node.count("estop_ignored_commands")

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
        self.node.count("frames_out")
        self._frame_batches[keys.CAN_TX].add(msg, protocol.frame_name(msg.arbitration_id), now_ns())
        return True

    def _on_tx_queue_full(self, exc: Exception) -> None:
        self.node.count("tx_queue_full")
        if not self._tx_queue_full:
            self._tx_queue_full = True
            self.node.fault("can_tx_queue_full", f"CAN transmit queue full, frames dropped: {exc}",
                            severity="warning")

    def _send_setpoint(self, ch: JointChannel, position: float, velocity: float, mode: str) -> bool:
        try:
            msg = protocol.encode_setpoint(ch.node, position, velocity, mode, ch.tx_counter, ch.limits)
        except UnsafeSetpointError as exc:
            self.node.count("blocked_unsafe")
            self.log.error("unsafe setpoint blocked", error=str(exc))
            return False
        if not self._send(msg):
            return False
        ch.tx_counter = (ch.tx_counter + 1) % protocol.COUNTER_MODULO
        ch.last_commanded_rad, ch.last_commanded_ns = position, now_ns()
        return True

    def _send_stop(self, command: str) -> None:
        self._send(protocol.encode_stop(command, self._stop_counter))
        self._stop_counter = (self._stop_counter + 1) % protocol.COUNTER_MODULO
        self._last_stop_sent = time.monotonic()

    def _enter_hold(self, ch: JointChannel, t: int) -> None:
        if not ch.holding or ch.hold_rad is None:
            ch.holding = True
            source = ch.measured_rad if ch.measured_rad is not None else ch.last_commanded_rad
            ch.hold_rad = None if source is None else hold_position(source, ch.limits)

    def _send_hold(self, ch: JointChannel) -> None:
        if ch.hold_rad is not None and self._send_setpoint(ch, ch.hold_rad, 0.0, "hold"):
            self.node.count("hold_frames")

    # -- watchdog (timer thread) -------------------------------------------------------------------
    def watchdog_tick(self) -> None:
        self._check_watchdogs()
        for batch in self._frame_batches.values():
            batch.flush()

    def _check_watchdogs(self) -> None:
        t = now_ns()
        timeout_ns = self.cfg.bridge.setpoint_timeout_ms * 1e6
        silent_ns = self.cfg.bridge.heartbeat_timeout_ms * 1e6
        with self._lock:
            for ch in self.channels.values():
                self._check_node(ch, t, silent_ns)
            if self.estop_latched:
                if time.monotonic() - self._last_stop_sent >= STOP_REPEAT_S:
                    self._send_stop("stop")
                return
            for ch in self.channels.values():
                timed_out = t - ch.last_setpoint_ns > timeout_ns
                if timed_out and not ch.holding and ch.last_setpoint_mode == "hold":
                    self.node.count("setpoint_streams_ended")  # the sender held the joint, then stopped
                elif timed_out and not ch.holding and "timeout" not in ch.setpoint_faults:
                    ch.setpoint_faults.add("timeout")
                    self.node.count("setpoint_timeouts")
                    self.node.fault("setpoint_timeout", f"{ch.leg} {ch.joint}: no setpoint for "
                                    f"{self.cfg.bridge.setpoint_timeout_ms:g} ms, holding", severity="hold",
                                    leg=ch.leg, joint=ch.joint)
                if timed_out or self.leg_held(ch.leg):
                    self._enter_hold(ch, t)
                    self._send_hold(ch)

    def _check_node(self, ch: JointChannel, t: int, silent_ns: float) -> None:
        silent = t - ch.last_state_ns > silent_ns or t - ch.last_heartbeat_ns > silent_ns
        if silent and not self._bus_down.is_set():
            if PCB_SILENT not in ch.conditions:
                self._raise(ch, PCB_SILENT, t, "no state or heartbeat for "
                            f"{self.cfg.bridge.heartbeat_timeout_ms:g} ms")
        elif not silent and PCB_SILENT in ch.conditions:
            self._clear(ch, PCB_SILENT, t)
        for code in EVENT_CONDITIONS:
            last = ch.conditions.get(code)
            if last is not None and t - last > silent_ns:
                self._clear(ch, code, t)

    # -- health ----------------------------------------------------------------------------------
    def _health(self) -> dict[str, Any]:
        for name, samples in (("can_to_state", self._latency_ns), ("can_to_setpoint", self._e2e_ns)):
            lat = sorted(samples)
            if lat:
                self.node.latency_us[f"{name}_p50"] = lat[len(lat) // 2] / 1e3
                self.node.latency_us[f"{name}_p99"] = lat[min(len(lat) - 1, int(len(lat) * 0.99))] / 1e3
        held = [leg for leg in keys.LEGS if self.leg_held(leg)]
        state = "fault" if self.estop_latched or self._bus_down.is_set() else ("degraded" if held else "ok")
        return {"state": state, "counters": {"watchdog_overruns": self._watchdog.overruns,
                                             "calibrated": int(self.calibration is not None),
                                             "legs_held": len(held), "estop_latched": int(self.estop_latched)}}


def run(cfg: Config, duration_s: float | None = None) -> int:
    with Node("bridge", cfg) as node:
        node.install_signal_handlers()
        bridge = Bridge(node, cfg).start()
        try:
            node.run_until_stopped(duration_s)
        finally:
            bridge.stop()
    return 0
