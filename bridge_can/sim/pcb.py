"""Six emulated joint PCBs on one python-can bus, driven by one timer thread (all frames of a tick
sent together: low CPU on a shared machine, no drift thanks to absolute deadlines)."""

from __future__ import annotations

import math
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from bridge_can import protocol
from bridge_can.protocol import FrameError, FrameKind
from bridge_can.sim.faults import FaultInjector, FaultSpec
from bridge_can.sim.motion import ReplayMotion, TrackMotion
from bridge_can.timer import PeriodicTimer
from shared import keys
from shared.config import Config, JointLimits
from shared.keys import JointName, Leg
from shared.messages import STATUS_HOLDING
from shared.node import Node
from shared.pose import REFERENCE_POSE_DEG

HEARTBEAT_HZ = 20.0
PHASE_HZ = 100.0


MAX_ACTUATOR_STEP_S = 0.01  # the actuator model's largest stable integration step


@dataclass
class SimJoint:
    leg: Leg
    joint: JointName
    node: int
    limits: JointLimits
    actuator: TrackMotion
    counter: int = 0
    heartbeat_counter: int = 0
    holding: bool = False
    delayed: list[tuple[float, can.Message]] = field(default_factory=list)


def drive(cfg: Config, leg: Leg, joint: JointName, rng: random.Random) -> TrackMotion:
    """The joint's simulated drive as configured in [sim]."""
    sim = cfg.sim
    unknown = set(sim.zero_offset_deg) - {f"{lg}_{jt}" for lg, jt in keys.ALL_JOINTS}
    if unknown:
        raise ValueError(f"sim.zero_offset_deg: unknown joints {sorted(unknown)} (use e.g. left_knee_flexion)")
    return TrackMotion(cfg.limits(joint), sim.drive_tau_s, math.radians(sim.zero_offset_deg.get(f"{leg}_{joint}", 0.0)),
                       math.radians(sim.encoder_noise_deg), math.radians(sim.encoder_resolution_deg), rng,
                       math.radians(REFERENCE_POSE_DEG[joint]))  # the pilot stands upright (the models' reference)


class SimListener(can.Listener):
    def __init__(self, sim: PcbSimulator) -> None:
        self.sim = sim

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self.sim.on_frame(msg)
        except Exception:
            self.sim.counts["rx_errors"] += 1

    def on_error(self, exc: Exception) -> bool:  # type: ignore[override]
        self.sim.counts["bus_errors"] += 1
        time.sleep(0.05)
        return True


class PcbSimulator:
    """`mode` replay: joints play `replay`; track: each joint's drive (`drive`) follows the setpoint
    frames. A stop frame freezes every joint (the replay clock pauses, the drives hold) until a release
    frame."""

    def __init__(self, cfg: Config, bus: can.BusABC, mode: str = "replay", replay: ReplayMotion | None = None,
                 faults: list[FaultSpec] | tuple[FaultSpec, ...] = (), node: Node | None = None) -> None:
        if mode == "replay" and replay is None:
            raise ValueError("replay mode needs a ReplayMotion")
        self.cfg, self.bus, self.mode, self.replay, self.node = cfg, bus, mode, replay, node
        self.faults = FaultInjector(faults, seed=cfg.sim.seed)
        self.rng = random.Random(cfg.sim.seed)
        noise = random.Random(cfg.sim.seed + 1)  # the encoders' own: fault draws stay as they were
        self.joints = [SimJoint(leg, joint, cfg.node_id(leg, joint), cfg.limits(joint),
                                drive(cfg, leg, joint, noise)) for leg, joint in keys.ALL_JOINTS]
        self.by_node = {j.node: j for j in self.joints}
        self.counts: dict[str, int] = dict.fromkeys(
            ("frames_out", "setpoints_in", "rx_invalid", "rx_unsafe", "rx_counter_errors", "stops", "rx_errors",
             "bus_errors", "send_errors", "injected"), 0)
        self.stopped = False
        self.dt_s = 1.0 / cfg.rates.sim_joint_hz
        self.t_s = 0.0  # simulated time: pauses while stopped
        self._last_tick_s: float | None = None
        self._start = time.monotonic()
        self._lock = threading.Lock()
        self._ticks = 0
        self._rx_counters: dict[int, int] = {}
        self._heartbeat_every = max(1, round(cfg.rates.sim_joint_hz / HEARTBEAT_HZ))
        self._phase_every = max(1, round(cfg.rates.sim_joint_hz / PHASE_HZ))
        self._phase_pubs = {leg: node.publisher(keys.sim_phase(leg)) for leg in keys.LEGS} if node else {}
        self._notifier: can.Notifier | None = None
        self._timer = PeriodicTimer(self.dt_s, self.tick, "sim-pcb")

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> PcbSimulator:
        self._start = time.monotonic()
        # A PCB listens to setpoints and stops only (udp_multicast also echoes our own state frames).
        self.bus.set_filters(protocol.receive_filters(FrameKind.SETPOINT, FrameKind.STOP))
        self._notifier = can.Notifier(self.bus, [SimListener(self)], timeout=0.1)
        self._timer.start()
        return self

    def stop(self) -> None:
        self._timer.stop()
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)

    def health(self) -> dict[str, Any]:
        """The Node.health_extra part: counters, and the ticks that ran late (`Health.stalls_ns`), which
        tell a starved simulator's late frames from a bridge's fault."""
        return {"counters": dict(self.counts, ticks=self._timer.ticks, overruns=self._timer.overruns),
                "stalls_ns": self._timer.take_stalls()}

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self._start

    def inject(self, spec: FaultSpec | str) -> None:
        """Start a fault now (its `start`/`for` count from this moment)."""
        spec = FaultSpec.parse(spec) if isinstance(spec, str) else spec
        self.faults.inject(spec, at_s=self.elapsed_s)

    def clear_faults(self) -> None:
        self.faults.clear()

    # -- receiving (Notifier thread) -------------------------------------------------------------
    def on_frame(self, msg: can.Message) -> None:
        try:
            frame = protocol.decode(msg)
        except FrameError:
            self.counts["rx_invalid"] += 1
            return
        if frame.kind is FrameKind.STOP:
            with self._lock:
                self.stopped = frame.signals["command"] == protocol.STOP_COMMANDS["stop"]
                for j in self.joints:
                    j.actuator.freeze()
            self.counts["stops"] += 1
        elif frame.kind is FrameKind.SETPOINT and frame.node in self.by_node:
            self._on_setpoint(self.by_node[frame.node], frame.signals)

    def _on_setpoint(self, j: SimJoint, s: dict[str, float]) -> None:
        self.counts["setpoints_in"] += 1
        last = self._rx_counters.get(j.node)
        if last is not None and int(s["counter"]) != (last + 1) % protocol.COUNTER_MODULO:
            self.counts["rx_counter_errors"] += 1
        self._rx_counters[j.node] = int(s["counter"])
        lim = j.limits
        if not lim.position_min <= s["position"] <= lim.position_max:
            self.counts["rx_unsafe"] += 1  # a real PCB refuses it too
            return
        mode = protocol.MODE_NAMES[int(s["mode"])]
        with self._lock:
            j.holding = mode != "track"
            if not self.stopped and mode != "off":
                j.actuator.target_rad = s["position"]

    # -- sending (timer thread) ------------------------------------------------------------------
    def tick(self) -> None:
        now = self.elapsed_s
        with self._lock:
            # Simulated time follows the wall clock: a tick the OS ran late samples the gait where it
            # is now, so a loaded machine gives missing samples, never a slower walk.
            dt = self.dt_s if self._last_tick_s is None else max(0.0, now - self._last_tick_s)
            self._last_tick_s = now
            if not self.stopped:
                self.t_s += dt
                for j in self.joints:
                    j.actuator.step(min(dt, MAX_ACTUATOR_STEP_S))
            frames = [(j, self._state_frame(j, now)) for j in self.joints]
        heartbeat = self._ticks % self._heartbeat_every == 0
        for j, msg in frames:
            self._emit(j, msg, now)
            if heartbeat:
                pcb_state = "stopped" if self.stopped else "operational"
                self._emit(j, protocol.encode_heartbeat(j.node, pcb_state, j.heartbeat_counter), now)
                j.heartbeat_counter += 1
            self._flush_delayed(j, now)
        if self._phase_pubs and self.replay is not None and self._ticks % self._phase_every == 0:
            for leg, pub in self._phase_pubs.items():
                pub.put(leg=leg, phase=self.replay.phase(leg, self.t_s), uncertainty=0.0, valid=True,
                        cycle=int(self.t_s / self.replay.period_s))
        self._ticks += 1

    def _state_frame(self, j: SimJoint, now: float) -> can.Message:
        if self.mode == "replay" and self.replay is not None:
            position, velocity = self.replay.sample(j.leg, j.joint, self.t_s)
            if self.stopped:
                velocity = 0.0
        else:
            position, velocity = j.actuator.read(), j.actuator.velocity_rad_s
        status = STATUS_HOLDING if (self.stopped or j.holding) else 0
        fault = self.faults.active("status", j.node, now)
        if fault is not None:
            status |= fault.flags
        counter = j.counter
        if self.faults.active("corrupt_counter", j.node, now) is not None:
            counter = self.rng.randrange(protocol.COUNTER_MODULO)  # a counter out of sequence
            self.counts["injected"] += 1
        j.counter = (j.counter + 1) % protocol.COUNTER_MODULO
        return protocol.encode_state(j.node, position, velocity, status, counter)

    def _emit(self, j: SimJoint, msg: can.Message, now: float) -> None:
        """Send one frame through the injected faults."""
        inject = self.faults.active
        if inject("silence", j.node, now) or inject("drop", j.node, now):
            self.counts["injected"] += 1
            return
        if inject("corrupt_bytes", j.node, now):
            msg.data = bytearray(self.rng.randbytes(len(msg.data)))
            self.counts["injected"] += 1
        if inject("corrupt_length", j.node, now):
            msg.data = msg.data[:-1]
            msg.dlc = len(msg.data)
            self.counts["injected"] += 1
        delay = inject("delay", j.node, now)
        if delay is not None:
            j.delayed.append((now + delay.delay_ms / 1e3, msg))
            self.counts["injected"] += 1
            return
        copies = 2 if inject("duplicate", j.node, now) else 1
        self.counts["injected"] += copies - 1
        for _ in range(copies):
            self._send(msg)

    def _flush_delayed(self, j: SimJoint, now: float) -> None:
        while j.delayed and j.delayed[0][0] <= now:
            self._send(j.delayed.pop(0)[1])

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.01)
            self.counts["frames_out"] += 1
        except (can.CanError, OSError):
            self.counts["send_errors"] += 1
