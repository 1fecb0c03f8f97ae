"""A bridge + simulated PCBs + a bus observer, on one of three python-can interfaces.

virtual: everything in this process (the Bridge and PcbSimulator objects on a private virtual channel).
udp_multicast: real `exo bridge` and `exo sim pcb` child processes on the interface-local group, a
private UDP port per rig. socketcan: the same child processes on vcan0 (the HIL suite, tests/hil, which
tests/hil/run.py runs where a vcan0 exists or in user-mode Linux).
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import can
from conftest import wait_for

from bridge_can import protocol
from bridge_can.protocol import FrameError, FrameKind
from shared import keys
from shared.config import Config, load_config
from shared.messages import JointSetpoint, encode, now_ns
from shared.node import Node

INTERFACES = ["virtual", "udp_multicast"]  # + "socketcan" in tests/hil/test_bridge_socketcan.py




def free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


# Frame timestamps are wall-clock (the kernel's for udp/socketcan, the sender's for virtual); faults
# carry the sender's CLOCK_MONOTONIC. Both are put on this process's time.monotonic() axis, so that
# the order of bus frames and faults does not depend on how late a loaded machine delivers them.
WALL_MINUS_MONO = time.time() - time.monotonic()


@dataclass
class Seen:
    t: float  # when the frame was on the bus, time.monotonic() axis
    frame: protocol.Frame | None
    msg: can.Message


@dataclass
class BusObserver(can.Listener):
    """Every frame on the bus, decoded (None where it does not decode)."""

    frames: list[Seen] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_message_received(self, msg: can.Message) -> None:
        try:
            frame = protocol.decode(msg)
        except FrameError:
            frame = None
        t = msg.timestamp - WALL_MINUS_MONO if msg.timestamp else time.monotonic()
        with self.lock:
            self.frames.append(Seen(t, frame, msg))

    def on_error(self, exc: Exception) -> None:  # type: ignore[override]
        time.sleep(0.01)  # an interface taken down (tests/hil): keep observing once it is back

    def of(self, kind: FrameKind, nodes=None, since: float = 0.0, until: float = float("inf")) -> list[Seen]:
        with self.lock:
            return [s for s in self.frames if s.frame is not None and s.frame.kind is kind and since <= s.t < until
                    and (nodes is None or s.frame.node in nodes)]


class Rig:
    def __init__(self, interface: str, cfg: Config, overrides: dict, mode: str, faults: list[str]) -> None:
        self.interface, self.mode, self.fault_specs = interface, mode, faults
        # The shared test machine can delay Zenoh messages by tens of ms under load: a looser freshness
        # bound keeps the cases about what they test (staleness has its own case, at 3x the bound).
        extra: dict[str, object] = {"rates.health_hz": 10.0, "bridge.setpoint_max_age_ms": 250.0}
        if interface == "virtual":
            extra.update({"can.interface": "virtual", "can.channel": f"test-{uuid.uuid4().hex}"})
        elif interface == "udp_multicast":
            extra.update({"can.interface": "udp_multicast", "can.channel": cfg.sim.udp_channel,
                          "can.options.port": free_udp_port()})
        else:  # the channel comes with the overrides (tests/hil: vcan0)
            extra.update({"can.interface": "socketcan"})
        self.overrides = {**overrides, **extra}
        self.cfg = load_config(overrides=self.overrides, environ={})
        self.children: list[subprocess.Popen] = []
        self.objects: list = []
        self.nodes: list[Node] = []
        self.observer = BusObserver()
        self.faults_seen: list[tuple[float, object]] = []
        self.states: dict[tuple[str, str], object] = {}
        self.health: dict[str, object] = {}
        self.stalls: list[tuple[float, float]] = []  # every (due, ran) a process reported, time.monotonic() axis
        self.sim = None
        self.bridge = None

    # -- start / stop ----------------------------------------------------------------------------
    def start(self) -> Rig:
        from bridge_can.bus import open_bus

        self.obs_bus = open_bus(self.cfg.can)
        self.notifier = can.Notifier(self.obs_bus, [self.observer], timeout=0.1)
        self.tester = Node("tester", self.cfg)
        self.nodes.append(self.tester)
        self.tester.subscribe(keys.FAULT, lambda m, k: self.faults_seen.append((m.stamp_ns / 1e9, m)))
        self.tester.subscribe(keys.ALL_JOINT_STATES, lambda m, k: self.states.__setitem__((m.leg, m.joint), m))
        self.tester.subscribe(keys.ALL_HEALTH, self._on_health)
        self.raw_setpoint = self.tester.session.declare_publisher(keys.joint_setpoint("left", "knee_flexion"))
        if self.interface == "virtual":
            self._start_in_process()
        else:
            self._start_children()
        assert wait_for(lambda: len(self.states) == 6, 30), f"no joint states from all six PCBs: {list(self.states)}"
        # Settle: start-up silence faults (the bridge may have started before the PCBs) clear first.
        assert wait_for(lambda: self.bridge_health("legs_held") == 0, 10), "legs stay held after start-up"
        self.ready_at = time.monotonic()
        return self

    def _start_in_process(self) -> None:
        from bridge_can.bridge import Bridge
        from bridge_can.bus import open_bus
        from bridge_can.sim.faults import FaultSpec
        from bridge_can.sim.motion import ReplayMotion, load_replay_table, select_cycle
        from bridge_can.sim.pcb import PcbSimulator

        bridge_node = Node("bridge", self.cfg)
        self.nodes.append(bridge_node)
        self.bridge = Bridge(bridge_node, self.cfg).start()
        bridge_node.start_health()
        replay = ReplayMotion(select_cycle(*load_replay_table(self.cfg)[:1])) if self.mode == "replay" else None
        sim_node = Node("sim", self.cfg)
        self.nodes.append(sim_node)
        self.sim_bus = open_bus(self.cfg.can)
        specs = [FaultSpec.parse(f) for f in self.fault_specs]
        self.sim = PcbSimulator(self.cfg, self.sim_bus, self.mode, replay, specs, sim_node).start()
        sim_node.health_extra.append(self.sim.health)
        sim_node.start_health()

    def _start_children(self) -> None:
        from conftest import exo_cmd, set_args

        args = set_args(self.overrides)
        faults = [a for f in self.fault_specs for a in ("--fault", f)]
        self.children.append(subprocess.Popen(exo_cmd(*args, "bridge", "--duration", "120")))
        self.children.append(subprocess.Popen(
            exo_cmd(*args, "sim", "pcb", "--mode", self.mode, "--no-announce", "--duration", "120", *faults)))

    def close(self) -> None:
        if self.sim is not None:
            self.sim.stop()
            self.sim_bus.shutdown()
        if self.bridge is not None:
            self.bridge.stop()
        for child in self.children:
            child.terminate()
        exits = []
        for child in self.children:  # every child ends here, also when an earlier one failed
            try:
                exits.append((child.args[-6:], child.wait(10)))
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(5)
                exits.append((child.args[-6:], "killed after 10 s"))
        self.notifier.stop()
        self.obs_bus.shutdown()
        for node in reversed(self.nodes):
            with contextlib.suppress(Exception):
                node.close()
        assert all(code == 0 for _args, code in exits), f"child processes exited: {exits}"

    # -- helpers ---------------------------------------------------------------------------------
    def _on_health(self, m: Any, _key: str) -> None:
        self.health[m.service] = m
        self.stalls += [(a / 1e9, b / 1e9) for a, b in m.stalls_ns]

    def stalled(self, t0: float, t1: float) -> bool:
        """Whether a process of the rig (the bridge's watchdog, the simulated PCBs' timer) reported
        that it could not run at some time in [t0, t1] (time.monotonic() axis): what a starved
        machine delayed is excused by that record, not by a wider margin."""
        return any(a < t1 and b > t0 for a, b in list(self.stalls))

    def bridge_health(self, counter: str) -> int | None:
        h = self.health.get("bridge")
        return None if h is None else h.counters.get(counter, 0)

    def setpoint(self, leg, joint, position, velocity=0.0, mode="track", stamp_ns=None) -> None:
        """Publish a setpoint as the trajectory service would (raw, so that any stamp can be set)."""
        msg = JointSetpoint(stamp_ns=now_ns() if stamp_ns is None else stamp_ns, source="tester", seq=0, leg=leg,
                            joint=joint, position_rad=position, velocity_rad_s=velocity, mode=mode)
        self.tester.session.put(keys.joint_setpoint(leg, joint), encode(msg))

    def faults(self, code: str, active: bool = True, since: float = 0.0, leg=None) -> list:
        return [f for t, f in list(self.faults_seen) if f.code == code and f.active == active and t >= since
                and (leg is None or f.leg == leg)]

    def assert_every_setpoint_frame_safe(self) -> int:
        """Decode every setpoint frame seen on the bus and check it against the joint limits."""
        by_node = {self.cfg.node_id(leg, j): self.cfg.limits(j) for leg, j in keys.ALL_JOINTS}
        with self.observer.lock:
            seen = list(self.observer.frames)
        n = 0
        for s in seen:
            found = protocol.classify(s.msg.arbitration_id)
            if found is None or found[0] is not FrameKind.SETPOINT:
                continue
            assert s.frame is not None, f"undecodable setpoint frame on the bus: {s.msg}"
            lim = by_node[s.frame.node]
            pos, vel = s.frame.signals["position"], s.frame.signals["velocity"]
            assert lim.position_min <= pos <= lim.position_max, f"unsafe position on the bus: {s.frame}"
            assert abs(vel) <= lim.velocity_max, f"unsafe velocity on the bus: {s.frame}"
            n += 1
        return n


def node_of(cfg: Config, leg: str, joint: str) -> int:
    return cfg.node_id(leg, joint)


def leg_nodes(cfg: Config, leg: str) -> set[int]:
    return {node_of(cfg, leg, j) for j in keys.JOINTS}
