"""The bridge's decisions, without I/O: what to send to the PCBs, publish and report, given frames,
setpoints, commands and the time, as arguments. Deterministic; the shell (`bridge.py`) owns the bus,
the Notifier, reconnects and sending, and `exo replay --offline` runs the same core on a recording.

Every entry point takes the time (CLOCK_MONOTONIC ns, the message contract's) and returns actions,
in order: `Send` a frame, `Publish` a message, `Report` a fault. Whoever executes a `Send` tells the
core it went out (`sent`): a setpoint's rolling counter and the last commanded position advance only
with a frame that reached the bus, so the PCBs see sequential counters and every step is bounded
from what they were last told.

Frames: everything inside is in the encoders' frame (limits, steps, holds); states go out as
encoder − offset and setpoints come in as model angles, sent as model + offset (docs/calibration.md).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import can

from bridge_can import protocol
from bridge_can.protocol import FrameError, FrameKind, UnsafeSetpointError
from bridge_can.safety import CLAMPED, NONFINITE, STALE, STEP_LIMITED, check_setpoint, hold_position, step_window_s
from shared import keys
from shared.config import Config, JointLimits
from shared.estop import EstopLatch
from shared.keys import JointName, Leg
from shared.log import get_logger
from shared.messages import STATUS_FAULT_MASK, JointSetpoint, Severity, WalkCommand
from shared.service import LatencyStats

WATCHDOG_HZ = 100.0
STOP_REPEAT_NS = 100_000_000  # a latched e-stop is repeated, so a PCB that missed or rebooted gets it
STARTUP_GRACE_NS = 1_000_000_000  # a PCB gets this long to appear before it counts as silent
OWN_KINDS = (FrameKind.SETPOINT, FrameKind.STOP)  # udp_multicast echoes our own frames: skip them

# Per-node conditions that hold the node's whole leg (fault codes on exo/fault, severity "hold").
PCB_SILENT = "pcb_silent"
COUNTER_ERROR = "counter_error"
FRAME_ERROR = "frame_error"
PCB_STATUS = "pcb_status"
EVENT_CONDITIONS = (COUNTER_ERROR, FRAME_ERROR)  # clear after a quiet heartbeat timeout
SETPOINT_TIMEOUT = "setpoint_timeout"
# The setpoint checks' reasons → (fault code, counter): one name per condition.
SETPOINT_REASONS = {NONFINITE: ("setpoint_nonfinite", "rejected"), STALE: ("setpoint_stale", "stale"),
                    CLAMPED: ("setpoint_clamped", "clamped"), STEP_LIMITED: ("setpoint_step_limited", "step_limited")}


@dataclass(slots=True)
class Send:
    """A frame for the bus. `kind`: "setpoint", "hold" (a setpoint frame of a hold) or "stop"."""

    frame: can.Message
    kind: str
    joint: tuple[Leg, JointName] | None = None
    position_rad: float = 0.0
    input_stamp_ns: int | None = None  # the joint sample behind a tracked setpoint (end-to-end latency)
    stamp_ns: int | None = None  # the time the trajectory computed a tracked setpoint for


@dataclass(slots=True)
class Publish:
    key: str
    fields: dict[str, Any]


@dataclass(slots=True)
class Report:
    """A fault raised (`active`) or cleared, as `Node.fault` publishes it."""

    code: str
    message: str
    severity: Severity
    active: bool = True
    leg: Leg | None = None
    joint: JointName | None = None


Action = Send | Publish | Report


@dataclass
class JointChannel:
    """One joint's PCB as the bridge knows it (all positions in the encoder's frame)."""

    leg: Leg
    joint: JointName
    node: int
    limits: JointLimits
    offset_rad: float = 0.0  # encoder = model + offset (the calibration applied since start)
    measured_rad: float | None = None
    last_state_ns: int = 0
    next_publish_ns: int = 0  # the next state-publication deadline (a grid at state_publish_hz)
    published_status: int = 0
    last_heartbeat_ns: int = 0
    rx_counter: int | None = None
    last_commanded_rad: float | None = None
    last_commanded_ns: int = 0  # when the last setpoint frame went out
    last_commanded_stamp_ns: int | None = None  # its setpoint's own stamp (None: a hold frame)
    last_setpoint_ns: int = 0  # arrival of the last valid setpoint
    last_setpoint_mode: str = "track"  # a stream that ends on "hold" ended on purpose (clean stop)
    holding: bool = True
    hold_rad: float | None = None
    tx_counter: int = 0
    status: int = 0
    heartbeat_fault: bool = False
    conditions: dict[str, int] = field(default_factory=dict)  # code → ns of its last occurrence
    setpoint_faults: set[str] = field(default_factory=set)  # active setpoint fault codes


class BridgeCore:
    def __init__(self, cfg: Config, started_ns: int, offsets_rad: dict[tuple[Leg, JointName], float] | None = None,
                 ) -> None:
        self.cfg = cfg
        self.log = get_logger("bridge")
        self.counters: Counter[str] = Counter()
        self.channels: dict[tuple[Leg, JointName], JointChannel] = {}
        self.by_node: dict[int, JointChannel] = {}
        # A PCB gets STARTUP_GRACE_NS to appear (the PCBs, or a restarted bridge's bus, may come up a
        # moment after the bridge); once heard, the heartbeat timeout holds.
        appear_by = started_ns + max(int(STARTUP_GRACE_NS - cfg.bridge.heartbeat_timeout_ms * 1e6), 0)
        for leg, joint in keys.ALL_JOINTS:
            lim = cfg.limits(joint)
            ch = JointChannel(leg, joint, cfg.node_id(leg, joint), lim, (offsets_rad or {}).get((leg, joint), 0.0),
                              last_state_ns=appear_by, last_heartbeat_ns=appear_by)
            self.channels[(leg, joint)] = ch
            self.by_node[ch.node] = ch
        self.estop = EstopLatch()
        self.bus_up = True  # the shell says when the bus fails and when it is back
        self._stop_counter = 0
        self._last_stop_ns: int | None = None
        self._leg_faulted: dict[Leg, bool] = dict.fromkeys(keys.LEGS, False)
        hz = cfg.bridge.state_publish_hz
        self._publish_interval_ns = int(1e9 / hz) if hz > 0 else 0
        self.e2e = LatencyStats()  # CAN state frame arrival → the setpoint computed from it sent
        self.step_window_s = step_window_s(cfg.rates.control_hz)

    # -- CAN → Zenoh -------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, t_ns: int) -> tuple[list[Action], str | None, bool]:
        """A received frame: (actions, its DBC name, whether it belongs in `exo/can/rx`)."""
        found = protocol.classify(msg.arbitration_id)
        if found is not None and found[0] in OWN_KINDS and not msg.is_error_frame:
            return [], None, False  # our own frame, echoed (sent frames are recorded when sent)
        try:
            frame = protocol.decode(msg)
        except FrameError as exc:
            return self._on_bad_frame(found, exc, t_ns), None, not (found is not None and found[0] in OWN_KINDS)
        self.counters["frames_in"] += 1
        ch = self.by_node.get(frame.node)
        if ch is None:
            self.counters["unknown_node"] += 1
            return [], frame.name, True
        if frame.kind is FrameKind.STATE:
            return self._on_state(ch, frame.signals, t_ns), frame.name, True
        return self._on_heartbeat(ch, frame.signals, t_ns), frame.name, True

    def _on_state(self, ch: JointChannel, s: dict[str, float], t0: int) -> list[Action]:
        out: list[Action] = []
        counter, status = int(s["counter"]), int(s["status"])
        if ch.rx_counter is not None and counter != (ch.rx_counter + 1) % protocol.COUNTER_MODULO:
            self.counters["counter_errors"] += 1
            out += self._raise(ch, COUNTER_ERROR, t0, f"counter {ch.rx_counter} → {counter}")
        ch.rx_counter = counter
        ch.measured_rad, ch.last_state_ns, ch.status = s["position"], t0, status
        out += self._set_status_condition(ch, t0)
        if t0 < ch.next_publish_ns and status == ch.published_status:
            self.counters["states_decimated"] += 1
            return out
        # The first frame at or after each deadline goes out at once: exactly the configured rate on
        # average, and no frame waits.
        ch.next_publish_ns += self._publish_interval_ns
        if ch.next_publish_ns <= t0:
            ch.next_publish_ns = t0 + self._publish_interval_ns
        ch.published_status = status
        out.append(Publish(keys.joint_state(ch.leg, ch.joint), {
            "stamp_ns": t0, "leg": ch.leg, "joint": ch.joint, "position_rad": s["position"] - ch.offset_rad,
            "velocity_rad_s": s["velocity"], "status": status, "counter": counter}))
        return out

    def _on_heartbeat(self, ch: JointChannel, s: dict[str, float], t0: int) -> list[Action]:
        ch.last_heartbeat_ns = t0
        ch.heartbeat_fault = int(s["pcb_state"]) == protocol.PCB_STATES["fault"]
        return self._set_status_condition(ch, t0)

    def _on_bad_frame(self, found: tuple[FrameKind, int] | None, exc: FrameError, t0: int) -> list[Action]:
        self.counters["dropped"] += 1
        self.counters[f"dropped:{exc.reason}"] += 1
        if found is not None and found[0] in OWN_KINDS:
            return []
        ch = self.by_node.get(found[1]) if found else None
        return self._raise(ch, FRAME_ERROR, t0, str(exc)) if ch is not None else []

    # -- leg conditions --------------------------------------------------------------------------
    def _raise(self, ch: JointChannel, code: str, t: int, detail: str) -> list[Action]:
        first = code not in ch.conditions
        ch.conditions[code] = t
        if not first:
            return []
        self._update_leg(ch.leg, t)
        return [Report(code, f"node {ch.node} ({ch.leg} {ch.joint}): {detail}", "hold", leg=ch.leg, joint=ch.joint)]

    def _clear(self, ch: JointChannel, code: str, t: int) -> list[Action]:
        if ch.conditions.pop(code, None) is None:
            return []
        self._update_leg(ch.leg, t)
        return [Report(code, f"node {ch.node} ({ch.leg} {ch.joint}): cleared", "hold", active=False,
                       leg=ch.leg, joint=ch.joint)]

    def _set_status_condition(self, ch: JointChannel, t: int) -> list[Action]:
        if ch.status & STATUS_FAULT_MASK or ch.heartbeat_fault:
            return self._raise(ch, PCB_STATUS, t, f"status 0x{ch.status:02x}, heartbeat fault {ch.heartbeat_fault}")
        if PCB_STATUS in ch.conditions:
            return self._clear(ch, PCB_STATUS, t)
        return []

    def _update_leg(self, leg: Leg, t: int) -> None:
        faulted = any(ch.conditions for ch in self.channels.values() if ch.leg == leg)
        if faulted and not self._leg_faulted[leg]:
            for ch in self.channels.values():
                if ch.leg == leg:
                    self._enter_hold(ch)
        self._leg_faulted[leg] = faulted

    def leg_held(self, leg: Leg) -> bool:
        return self._leg_faulted[leg] or not self.bus_up

    # -- Zenoh → CAN -------------------------------------------------------------------------------
    def on_setpoint(self, sp: JointSetpoint, key: str, t: int) -> list[Action]:
        ch = self.channels.get((sp.leg, sp.joint))
        if ch is None or keys.joint_setpoint(sp.leg, sp.joint) != key:
            self.counters["wrong_key"] += 1  # a setpoint for one joint published on another's key
            return []
        commanded = ch.last_commanded_rad is not None
        reference = ch.last_commanded_rad if commanded else ch.measured_rad
        # From the measured position (nothing sent yet), the joint may have moved since its state.
        since_last_s = self._since_last_s(ch, sp, t) if commanded else self.step_window_s
        # Into the encoders' frame first: every check below is against the mechanism's limits.
        verdict = check_setpoint(sp.position_rad + ch.offset_rad, sp.velocity_rad_s, sp.stamp_ns, t, reference,
                                 ch.limits, self.cfg.bridge, since_last_s, self.step_window_s)
        out = self._setpoint_faults(ch, verdict.reasons, sp)
        if not verdict.send:
            return out
        ch.last_setpoint_ns, ch.last_setpoint_mode = t, sp.mode
        if self.estop_latched or self.leg_held(ch.leg):
            self.counters["suppressed"] += 1
            return out
        if reference is None:  # position never measured: a step from it cannot be bounded
            self.counters["no_position"] += 1
            return out
        if ch.holding:
            ch.holding = False
            if SETPOINT_TIMEOUT in ch.setpoint_faults:
                ch.setpoint_faults.discard(SETPOINT_TIMEOUT)
                out.append(Report(SETPOINT_TIMEOUT, f"{ch.leg} {ch.joint}: setpoints resumed", "hold", active=False,
                                  leg=ch.leg, joint=ch.joint))
        send = self._setpoint_frame(ch, verdict.position_rad, verdict.velocity_rad_s, sp.mode, "setpoint",
                                    sp.input_stamp_ns, sp.stamp_ns)
        return out + ([send] if send is not None else [])

    @staticmethod
    def _since_last_s(ch: JointChannel, sp: JointSetpoint, t: int) -> float:
        """The time a step spans: since the last frame went out, or between the two setpoints' own
        stamps when that is longer. A frame that arrives late and the next one on time reach the bus a
        few ms apart, yet their steps are a full period of the trajectory's; measured by arrival alone,
        a fast knee's on-time frame was refused (issue 38). A stamp's age is bounded by
        setpoint_max_age_ms and the licence by the step window, so no stamp buys more than the window."""
        since_sent = t - ch.last_commanded_ns
        if ch.last_commanded_stamp_ns is not None:
            since_sent = max(since_sent, sp.stamp_ns - ch.last_commanded_stamp_ns)
        return since_sent / 1e9

    def _setpoint_faults(self, ch: JointChannel, reasons: list[str], sp: JointSetpoint) -> list[Action]:
        out: list[Action] = []
        for reason, (code, counter) in SETPOINT_REASONS.items():
            if reason in reasons:
                self.counters[counter] += 1
                if code not in ch.setpoint_faults:
                    ch.setpoint_faults.add(code)
                    out.append(Report(code, f"{ch.leg} {ch.joint}: setpoint {sp.position_rad!r} rad, "
                                      f"{sp.velocity_rad_s!r} rad/s ({reason})", "warning", leg=ch.leg, joint=ch.joint))
            elif code in ch.setpoint_faults and (reason in (CLAMPED, STEP_LIMITED) or not reasons):
                ch.setpoint_faults.discard(code)
                out.append(Report(code, f"{ch.leg} {ch.joint}: setpoints valid again", "warning", active=False,
                                  leg=ch.leg, joint=ch.joint))
        return out

    def on_command(self, cmd: WalkCommand, t: int) -> list[Action]:
        """The loop's one latch rule (shared/estop.py): an e-stop latches, a stand releases it."""
        was_latched = self.estop.latched
        verdict = self.estop.on_command(cmd.mode)
        if verdict == "latch":
            if was_latched:
                return [self._stop_frame("stop", t)]
            return [self._stop_frame("stop", t),
                    Report("estop", f"e-stop ({cmd.source}): stop frame broadcast, latched until a stand command",
                           "stop")]
        if verdict == "release":
            for ch in self.channels.values():
                self._enter_hold(ch)
                ch.last_setpoint_ns = 0
            return [self._stop_frame("release", t),
                    Report("estop", "e-stop released by a stand command; joints held", "stop", active=False)]
        if verdict == "refused":
            self.counters["estop_ignored_commands"] += 1
        return []

    @property
    def estop_latched(self) -> bool:
        return self.estop.latched

    # -- frames ------------------------------------------------------------------------------------
    def _setpoint_frame(self, ch: JointChannel, position: float, velocity: float, mode: str, kind: str,
                        input_stamp_ns: int | None = None, stamp_ns: int | None = None) -> Send | None:
        try:
            frame = protocol.encode_setpoint(ch.node, position, velocity, mode, ch.tx_counter, ch.limits)
        except UnsafeSetpointError as exc:
            self.counters["blocked_unsafe"] += 1
            self.log.error("unsafe setpoint blocked", error=str(exc))
            return None
        return Send(frame, kind, (ch.leg, ch.joint), position, input_stamp_ns, stamp_ns)

    def _stop_frame(self, command: str, t: int) -> Send:
        frame = protocol.encode_stop(command, self._stop_counter)
        self._stop_counter = (self._stop_counter + 1) % protocol.COUNTER_MODULO
        self._last_stop_ns = t
        return Send(frame, "stop")

    def sent(self, send: Send, t: int) -> None:
        """`send` reached the bus at `t`."""
        self.counters["frames_out"] += 1
        if send.joint is None:
            return
        ch = self.channels[send.joint]
        ch.tx_counter = (ch.tx_counter + 1) % protocol.COUNTER_MODULO
        ch.last_commanded_rad, ch.last_commanded_ns = send.position_rad, t
        ch.last_commanded_stamp_ns = send.stamp_ns
        self.counters["setpoints_sent" if send.kind == "setpoint" else "hold_frames"] += 1
        if send.input_stamp_ns is not None:
            self.e2e.add((t - send.input_stamp_ns) / 1e3)

    def _enter_hold(self, ch: JointChannel) -> None:
        if not ch.holding or ch.hold_rad is None:
            ch.holding = True
            source = ch.measured_rad if ch.measured_rad is not None else ch.last_commanded_rad
            ch.hold_rad = None if source is None else hold_position(source, ch.limits)

    def _hold_frame(self, ch: JointChannel) -> list[Action]:
        if ch.hold_rad is None:
            return []
        send = self._setpoint_frame(ch, ch.hold_rad, 0.0, "hold", "hold")
        return [send] if send is not None else []

    # -- watchdog ----------------------------------------------------------------------------------
    def tick(self, t: int) -> list[Action]:
        """The watchdog (WATCHDOG_HZ): silent PCBs, the e-stop's repeat, setpoint timeouts, holds."""
        silent_ns = self.cfg.bridge.heartbeat_timeout_ms * 1e6
        out: list[Action] = []
        for ch in self.channels.values():
            out += self._check_node(ch, t, silent_ns)
        if self.estop_latched:
            if self._last_stop_ns is None or t - self._last_stop_ns >= STOP_REPEAT_NS:
                out.append(self._stop_frame("stop", t))
            return out
        timeout_ns = self.cfg.bridge.setpoint_timeout_ms * 1e6
        for ch in self.channels.values():
            timed_out = t - ch.last_setpoint_ns > timeout_ns
            if timed_out and not ch.holding and ch.last_setpoint_mode == "hold":
                self.counters["setpoint_streams_ended"] += 1  # the sender held the joint, then stopped
            elif timed_out and not ch.holding and SETPOINT_TIMEOUT not in ch.setpoint_faults:
                ch.setpoint_faults.add(SETPOINT_TIMEOUT)
                self.counters["setpoint_timeouts"] += 1
                out.append(Report(SETPOINT_TIMEOUT, f"{ch.leg} {ch.joint}: no setpoint for "
                                  f"{self.cfg.bridge.setpoint_timeout_ms:g} ms, holding", "hold",
                                  leg=ch.leg, joint=ch.joint))
            if timed_out or self.leg_held(ch.leg):
                self._enter_hold(ch)
                out += self._hold_frame(ch)
        return out

    def _check_node(self, ch: JointChannel, t: int, silent_ns: float) -> list[Action]:
        out: list[Action] = []
        silent = t - ch.last_state_ns > silent_ns or t - ch.last_heartbeat_ns > silent_ns
        if silent and self.bus_up:
            if PCB_SILENT not in ch.conditions:
                out += self._raise(ch, PCB_SILENT, t, f"no state or heartbeat for "
                                   f"{self.cfg.bridge.heartbeat_timeout_ms:g} ms")
        elif not silent and PCB_SILENT in ch.conditions:
            out += self._clear(ch, PCB_SILENT, t)
        for code in EVENT_CONDITIONS:
            last = ch.conditions.get(code)
            if last is not None and t - last > silent_ns:
                out += self._clear(ch, code, t)
        return out

    def stop(self, t: int) -> list[Action]:
        """Last words: a hold for every joint whose position is known (none during an e-stop)."""
        if self.estop_latched:
            return []
        out: list[Action] = []
        for ch in self.channels.values():
            self._enter_hold(ch)
            out += self._hold_frame(ch)
        return out

    def health(self) -> dict[str, Any]:
        held = [leg for leg in keys.LEGS if self.leg_held(leg)]
        state = "fault" if self.estop_latched or not self.bus_up else ("degraded" if held else "ok")
        return {"state": state, "counters": {**self.counters, "legs_held": len(held),
                                             "estop_latched": int(self.estop_latched)}}


def calibration_offsets(calibration: dict | None) -> dict[tuple[Leg, JointName], float]:
    """The stored calibration's zero offsets (degrees, `leg_joint`) in radians per joint."""
    offsets = (calibration or {}).get("zero_offset_deg", {})
    return {(leg, joint): math.radians(float(offsets.get(f"{leg}_{joint}", 0.0))) for leg, joint in keys.ALL_JOINTS}
