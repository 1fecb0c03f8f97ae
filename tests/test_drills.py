"""Reliability drills (issue 9): faults injected into one real walk, every outcome read back from the MCAP.

One `exo up --record` session (router, recorder, bridge, period, phase and trajectory as real processes,
private Zenoh port, private udp_multicast CAN port). The six simulated PCBs run in this process
(`PcbSimulator` in the closed loop — the drives follow the setpoints — on the same bus, announcing
the pilot like `exo sim pcb`),
so that CAN faults start and stop exactly when a drill says. A tap on the bus keeps every setpoint frame.
The drills run one after another, each waiting for recovery before the next; then the system is stopped
and each drill is judged from the recording (`exo/can/tx`, `exo/fault`, `exo/health/*`):

- no setpoint outside the joint limits reaches the bus (every recorded setpoint frame, and every frame
  the tap saw, also while the recorder or the bridge was down),
- the affected joints are held: a `hold` frame for each within HOLD_BOUND_S of its last track frame,
- the expected fault is published (and cleared where the condition clears),
- the system recovers: track frames for every joint after the fault cleared, killed processes restarted,
- the recording is intact: every file readable, every message valid against its channel's schema.

No timed pass/fail beyond generous safety bounds; measured figures go to `docs/reliability.md`
(printed as a table with `-s`).
"""

from __future__ import annotations

import itertools
import json
import os
import re
import resource
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import jsonschema
import pytest
from conftest import TEST_RATES, exo_cmd, free_port, overrides_for_port, set_args
from helpers.can_rig import free_udp_port
from helpers.continuity import jumps, stalls
from helpers.recording import Alive, series, wait_for
from helpers.sched import threads_started_realtime
from test_supervisor import pid_alive, started_pids

from bridge_can import protocol
from bridge_can.bus import open_bus
from bridge_can.protocol import FrameKind
from bridge_can.sim.motion import ReplayMotion, load_replay_table, select_cycle
from bridge_can.sim.pcb import PcbSimulator
from recorder.reader import ScanResult, channel_schema, read_all, scan
from shared import keys
from shared.config import load_config
from shared.messages import (
    Fault,
    GaitPeriod,
    GaitPhase,
    JointSetpoint,
    JointState,
    PilotProfile,
    WalkCommand,
    encode,
    now_ns,
)
from shared.node import Node

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

# Watchdog (bridge.setpoint_timeout_ms, trajectory.stale_after_ms: 50 ms) + one 10 ms watchdog tick +
# ~90 ms of scheduling slack on 2 shared, loaded cores. Measured gaps are in docs/reliability.md.
HOLD_BOUND_S = 0.150
# From the injection to the hold: detection (setpoint timeout or stale phase 50 ms, PCB heartbeat
# timeout 100 ms) + the same slack.
REACT_BOUND_S = 0.100 + HOLD_BOUND_S
RECOVER_TIMEOUT_S = 60.0
FREEZE_S = 0.5
PHASE_FREEZE_S = 0.08
CAN_FAULT_S = 1.0
ALL_NODES = frozenset(range(1, 7))


@dataclass
class Drill:
    name: str
    injected: str
    nodes: frozenset[int]  # joints that must be held (PCB node ids); empty: none must be
    faults: tuple[str, ...]  # codes that must appear on exo/fault
    cleared: tuple[str, ...] = ()  # codes that must be cleared (active=False) afterwards
    t_start_ns: int = 0
    t_clear_ns: int = 0  # the fault condition ended (process back, PCB talking, limit lifted)
    t_resumed_ns: int = 0  # track frames again for every joint
    live_faults: set[str] = field(default_factory=set)
    notes: dict[str, object] = field(default_factory=dict)


class SetpointTap(can.Listener):
    """Every setpoint frame on the bus, with its arrival time (only those: the tap stays cheap)."""

    def __init__(self) -> None:
        self.frames: list[tuple[int, can.Message]] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        found = protocol.classify(msg.arbitration_id)
        if found is not None and found[0] is FrameKind.SETPOINT:
            with self.lock:
                self.frames.append((now_ns(), msg))

    def tracking(self, since_ns: int) -> set[int]:
        """Nodes that got a track-mode setpoint after `since_ns`."""
        with self.lock:
            recent = [m for t, m in reversed(self.frames) if t >= since_ns]
        return {f.node for f in map(protocol.decode, recent) if protocol.MODE_NAMES[f.signals["mode"]] == "track"}


class Walk:
    """The system under test: `exo up` as a child, PCBs + pilot + drill tools in this process."""

    def __init__(self, tmp: Path) -> None:
        udp_channel = load_config(environ={}).sim.udp_channel
        self.overrides = {**overrides_for_port(free_port()), "record.dir": str(tmp / "rec"),
                          "log.dir": str(tmp / "logs"), "pilot.state_file": str(tmp / "pilot.toml"),
                          "can.interface": "udp_multicast",
                          "can.channel": udp_channel, "can.options.port": free_udp_port(), **TEST_RATES}
        self.cfg = load_config(overrides=self.overrides, environ={})
        self.record = tmp / "walk.mcap"
        self.log_lines: list[str] = []
        self.up = subprocess.Popen(exo_cmd(*set_args(self.overrides), "up", "--record", str(self.record)),
                                   stderr=subprocess.PIPE, text=True)
        threading.Thread(target=self._drain, daemon=True).start()
        self.nodes: list[Node] = []
        self.buses: list[can.BusABC] = []
        self.sim: PcbSimulator | None = None
        self.drills: list[Drill] = []
        self.faults: list[Fault] = []
        self._announce_stop = threading.Event()

    def _drain(self) -> None:
        for line in self.up.stderr:
            self.log_lines.append(line)

    @property
    def log(self) -> str:
        return "".join(self.log_lines)

    # -- start / stop ----------------------------------------------------------------------------
    def start(self) -> None:
        assert wait_for(lambda: "all processes alive" in self.log, 180), f"exo up did not come up:\n{self.log[-3000:]}"
        cfg = self.cfg
        self.tool = Node("drill", cfg)
        self.nodes.append(self.tool)
        self.tool.subscribe(keys.FAULT, lambda m, _k: self.faults.append(m))
        self.alive = Alive(self.tool)
        self.tap = SetpointTap()
        tap_bus = open_bus(cfg.can)
        self.buses.append(tap_bus)
        self.tap_notifier = can.Notifier(tap_bus, [self.tap], timeout=0.1)
        df, synthetic = load_replay_table(cfg)
        self.cycle = select_cycle(df, cfg.sim.subject, cfg.sim.speed_m_s, synthetic)
        sim_node = Node("sim", cfg)
        self.nodes.append(sim_node)
        sim_bus = open_bus(cfg.can)
        self.buses.append(sim_bus)
        with threads_started_realtime(cfg.scheduling.realtime_priority):  # like `exo up --sim`'s simulator
            # The closed loop (cfg.sim.mode, `track` by default): the drives follow what reaches them.
            replay = ReplayMotion(self.cycle) if cfg.sim.mode == "replay" else None
            self.sim = PcbSimulator(cfg, sim_bus, cfg.sim.mode, replay, [], sim_node).start()
        self.profile_pub = sim_node.publisher(keys.PILOT_PROFILE)
        self.command_pub = sim_node.publisher(keys.PILOT_COMMAND)
        threading.Thread(target=self._announce, daemon=True).start()
        t = now_ns()
        assert self.wait_tracking(ALL_NODES, t), f"the loop never walked: tracking {self.tap.tracking(t)}"

    def announce(self) -> None:
        """Who walks and how fast, as `exo sim pcb` announces the replayed subject."""
        if self.cycle.profile is not None:
            self.profile_pub.put(**self.cycle.profile)
        self.command_pub.put(mode="walk", speed_m_s=min(max(self.cycle.speed_m_s, 0.0), 3.0))

    def _announce(self) -> None:
        """Once, as `exo sim pcb` does (the router keeps it for the services started later)."""
        self.profile_pub.wait_matched(10.0)
        self.command_pub.wait_matched(10.0)
        self.announce()

    def stop(self) -> int:
        self._announce_stop.set()
        self.up.send_signal(signal.SIGINT)
        try:
            code = self.up.wait(90)
        except subprocess.TimeoutExpired:
            self.up.kill()
            code = self.up.wait()
        if self.sim is not None:
            self.sim.stop()
        self.tap_notifier.stop()
        for bus in self.buses:
            bus.shutdown()
        for node in reversed(self.nodes):
            node.close()
        return code

    # -- helpers ---------------------------------------------------------------------------------
    def wait_tracking(self, nodes: frozenset[int], since_ns: int, timeout: float = RECOVER_TIMEOUT_S) -> bool:
        return wait_for(lambda: nodes <= self.tap.tracking(since_ns), timeout)

    def pid(self, name: str) -> int:
        return [p for n, p in started_pids(self.log) if n == name][-1]

    def starts(self, name: str) -> int:
        return sum(1 for n, _p in started_pids(self.log) if n == name)

    def fault_seen(self, code: str, since_ns: int, active: bool = True) -> bool:
        return any(f.code == code and f.active == active and f.stamp_ns >= since_ns for f in list(self.faults))

    def begin(self, drill: Drill) -> Drill:
        # Inject into a steady walk: every joint tracked in the last 50 ms (load can hold a leg briefly).
        drill.notes["steady"] = wait_for(lambda: self.tap.tracking(now_ns() - 50_000_000) == ALL_NODES, 10)
        drill.t_start_ns = now_ns()
        self.drills.append(drill)
        return drill

    def finish(self, drill: Drill, nodes: frozenset[int] = ALL_NODES) -> None:
        """Wait for track frames on every joint after the fault cleared, and the expected faults."""
        assert self.wait_tracking(nodes, drill.t_clear_ns), (
            f"{drill.name}: no recovery, tracking {self.tap.tracking(drill.t_clear_ns)}\n{self.log[-2000:]}")
        drill.t_resumed_ns = now_ns()
        wait_for(lambda: all(self.fault_seen(c, drill.t_start_ns) for c in drill.faults), 10)
        wait_for(lambda: all(self.fault_seen(c, drill.t_start_ns, active=False) for c in drill.cleared), 10)
        drill.live_faults = {f.code for f in list(self.faults) if f.stamp_ns >= drill.t_start_ns}
        time.sleep(0.5)  # a little steady walking between drills

    def drill_at(self, t_ns: int) -> str:
        """The drill whose span (from its start to the next one's) holds t_ns."""
        started = [d for d in self.drills if d.t_start_ns <= t_ns]
        return started[-1].name if started else "before the drills"

    # -- drills ----------------------------------------------------------------------------------
    def kill(self, name: str, nodes: frozenset[int], faults: tuple[str, ...], cleared: tuple[str, ...] = ()) -> None:
        drill = self.begin(Drill(f"kill -9 {name}", f"SIGKILL to the {name} process", nodes,
                                 ("process_restart", *faults), cleared))
        n_starts, old = self.starts(name), self.pid(name)
        os.kill(old, signal.SIGKILL)
        assert wait_for(lambda: self.starts(name) > n_starts, 30), f"{name} not restarted:\n{self.log[-2000:]}"
        new = self.pid(name)
        assert wait_for(lambda: name in self.alive.names and pid_alive(new), 60), f"{name} did not come back"
        drill.t_clear_ns = now_ns()
        drill.notes["pids"] = (old, new)
        self.finish(drill)

    def freeze(self, name: str, seconds: float, faults: tuple[str, ...]) -> None:
        drill = self.begin(Drill(f"SIGSTOP {name} {seconds:g} s", f"SIGSTOP to {name}, SIGCONT after {seconds:g} s",
                                 ALL_NODES, faults, faults))
        pid = self.pid(name)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(seconds)
        os.kill(pid, signal.SIGCONT)
        drill.t_clear_ns = now_ns()
        self.finish(drill)

    def can_fault(self, spec: str, node: int, faults: tuple[str, ...], seconds: float = CAN_FAULT_S) -> None:
        leg = next(leg for leg, j in keys.ALL_JOINTS if self.cfg.node_id(leg, j) == node)
        leg_nodes = frozenset(self.cfg.node_id(leg, j) for j in keys.JOINTS)
        drill = self.begin(Drill(f"CAN {spec.split(':')[0]} node {node}", f"`{spec},for={seconds:g}` (sim fault)",
                                 leg_nodes, faults, faults))
        self.sim.inject(f"{spec},for={seconds:g}")
        time.sleep(seconds)
        drill.t_clear_ns = now_ns()
        self.finish(drill)

    def bad_inputs(self) -> None:
        drill = self.begin(Drill("NaN / garbage / out-of-range inputs", "raw payloads on every input key",
                                 frozenset(), ("setpoint_clamped",), ("setpoint_clamped",)))
        restarts = self.log.count("process exited")
        session = self.tool.session
        pubs: dict[str, object] = {}

        def put(key: str, payload: bytes) -> None:
            pubs.setdefault(key, session.declare_publisher(key)).put(payload)  # type: ignore[attr-defined]

        for _ in range(20):  # ~1 s at ~20 Hz per key, interleaved with the real streams
            for key, payload in bad_payloads():
                put(key, payload)
            time.sleep(0.05)
        drill.t_clear_ns = now_ns()
        self.announce()  # the real pilot again
        self.finish(drill)
        drill.notes["restarts_during"] = self.log.count("process exited") - restarts

    def fill_disk(self) -> None:
        """The recorder's file-size limit lowered to the size already written (EFBIG, as a full disk),
        then lifted: the recorder must report, keep running, and record again into a new file."""
        drill = self.begin(Drill("recording disk full", "RLIMIT_FSIZE of the recorder lowered to its file's size, "
                                 "lifted after 2 s", frozenset(), ("record_write_failed",), ("record_write_failed",)))
        pid = self.pid("recorder")
        current = max(series(self.record), key=lambda p: p.stat().st_mtime)
        drill.notes["cut_file"] = current.name
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (current.stat().st_size, resource.RLIM_INFINITY))
        assert wait_for(lambda: self.fault_seen("record_write_failed", drill.t_start_ns), 20), "no write failure"
        time.sleep(2.0)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        assert wait_for(lambda: self.fault_seen("record_write_failed", drill.t_start_ns, active=False), 30), (
            "the recorder never recorded again")
        drill.t_clear_ns = now_ns()
        drill.notes["pid_unchanged"] = self.pid("recorder") == pid
        self.finish(drill)


def _msg(cls, **fields) -> bytes:
    return encode(cls(stamp_ns=now_ns(), source="drill", seq=0, **fields))


def bad_payloads() -> list[tuple[str, bytes]]:
    """For every input key: garbage, null / huge numbers (schema-invalid), and schema-valid extremes."""
    t = now_ns()
    header = b'"stamp_ns":%d,"source":"drill","seq":0' % t
    out: list[tuple[str, bytes]] = []
    for leg, joint in keys.ALL_JOINTS:
        lj = b'"leg":"%s","joint":"%s"' % (leg.encode(), joint.encode())
        for key, extra in ((keys.joint_state(leg, joint), b""), (keys.joint_setpoint(leg, joint), b',"mode":"track"')):
            out += [(key, b"\xff garbage"), (key, b"{}"), (key, b"NaN"),
                    (key, b'{%s,%s,"position_rad":null,"velocity_rad_s":0.0%s}' % (header, lj, extra)),
                    (key, b'{%s,%s,"position_rad":1e999,"velocity_rad_s":-1e999%s}' % (header, lj, extra))]
        out.append((keys.joint_state(leg, joint), _msg(JointState, leg=leg, joint=joint, position_rad=10.0,
                                                        velocity_rad_s=1e300)))
        # Schema-valid but far outside the joint's range: the bridge must clamp and step-limit it.
        out.append((keys.joint_setpoint(leg, joint), _msg(JointSetpoint, leg=leg, joint=joint, position_rad=10.0,
                                                           velocity_rad_s=1e300)))
        out.append((keys.joint_setpoint(leg, joint), _msg(JointSetpoint, leg=leg, joint=joint, position_rad=-1e300,
                                                           velocity_rad_s=-50.0)))
    for leg in keys.LEGS:
        key = keys.gait_phase(leg)
        out += [(key, b'{%s,"leg":"%s","phase":null,"uncertainty":0.0,"valid":true}' % (header, leg.encode())),
                (key, b'{%s,"leg":"%s","phase":1e999,"uncertainty":-1,"valid":true}' % (header, leg.encode())),
                (key, _msg(GaitPhase, leg=leg, phase=0.999, uncertainty=0.0, valid=True, cycle=10**9))]
    out += [(keys.GAIT_PERIOD, b'{%s,"period_s":null,"std_s":0.0,"prior_s":1.0,"prior_std_s":0.1,"speed_m_s":1.0}'
             % header),
            (keys.GAIT_PERIOD, b'{%s,"period_s":-1.0,"std_s":1e999,"prior_s":0,"prior_std_s":0,"speed_m_s":-1}'
             % header),
            (keys.GAIT_PERIOD, _msg(GaitPeriod, period_s=1e300, std_s=1e300, prior_s=1e-300, prior_std_s=0.0,
                                    speed_m_s=1e300)),
            (keys.PILOT_PROFILE, b'{%s,"age_years":null,"sex":"X","height_m":1e999,"mass_kg":-5}' % header),
            (keys.PILOT_PROFILE, _msg(PilotProfile, age_years=100.0, sex="F", height_m=2.3, mass_kg=200.0)),
            (keys.PILOT_COMMAND, b'{%s,"mode":"fly","speed_m_s":1e999}' % header),
            (keys.PILOT_COMMAND, b'{%s,"mode":"walk","speed_m_s":-3.0}' % header),
            (keys.PILOT_COMMAND, _msg(WalkCommand, mode="walk", speed_m_s=3.0))]
    for key in (keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.GAIT_PERIOD):
        out += [(key, b"\x00\x01\x02"), (key, b"[1, 2, 3]"), (key, b'{"stamp_ns": "soon"}')]
    return out


# -- reading the recording back ---------------------------------------------------------------------
@dataclass
class Recorded:
    files: list[Path]
    scans: list[ScanResult]
    frames: dict[int, list[tuple[int, str, float, float]]]  # node → (t_ns, mode, position, velocity)
    faults: list[Fault]
    health: list[dict]
    n_messages: int
    invalid: list[str]
    not_json: list[str]  # payloads that are not JSON at all (no JSON Schema can apply)


def read_recording(first: Path) -> Recorded:
    files = series(first)
    scans, frames, faults, health, invalid, n, not_json = [], {}, [], [], [], 0, []
    validators: dict[tuple[int, int], jsonschema.protocols.Validator] = {}
    for path in files:
        result = ScanResult()
        for channel, message in scan(path, result):
            n += 1
            try:
                data = json.loads(message.data)
            except ValueError:  # garbage bytes, kept verbatim: they must at least sit on a malformed channel
                not_json.append(f"{path.name} {channel.topic} malformed={channel.metadata.get('malformed')}: "
                                f"{message.data[:40]!r}")
                continue
            vid = (len(scans), channel.schema_id)
            if vid not in validators:
                schema = channel_schema(result, channel)
                validators[vid] = jsonschema.Draft202012Validator(schema or {})
            if not validators[vid].is_valid(data):
                invalid.append(f"{path.name} {channel.topic}: {message.data[:120]!r}")
            if channel.metadata.get("malformed") == "true":
                continue  # kept verbatim (no data lost), validated against the permissive schema
            if channel.topic == keys.CAN_TX:
                for f in data["frames"]:
                    msg = can.Message(arbitration_id=f["arbitration_id"], data=bytes.fromhex(f["data_hex"]),
                                      is_extended_id=f["is_extended"])
                    frame = protocol.decode(msg)
                    if frame.kind is FrameKind.SETPOINT:
                        s = frame.signals
                        frames.setdefault(frame.node, []).append(
                            (f["t_ns"], protocol.MODE_NAMES[s["mode"]], s["position"], s["velocity"]))
            elif channel.topic == keys.FAULT:
                faults.append(Fault(**data))
            elif channel.topic.startswith("exo/health/"):
                health.append(data)
        scans.append(result)
    for seq in frames.values():
        seq.sort()
    return Recorded(files, scans, frames, faults, health, n, invalid, not_json)


def hold_after(frames: list[tuple[int, str, float, float]], t_ns: int) -> tuple[float, float] | None:
    """For the first hold frame at or after `t_ns`: (s since the frame before it — the last track frame,
    or a hold where the joint was already held —, s since `t_ns`)."""
    for i, (t, mode, _p, _v) in enumerate(frames):
        if t >= t_ns and mode == "hold":
            return ((t - frames[i - 1][0]) / 1e9 if i else float("nan")), (t - t_ns) / 1e9
    return None


def node_name(cfg, node: int) -> str:
    return next(f"{leg} {j}" for leg, j in keys.ALL_JOINTS if cfg.node_id(leg, j) == node)


# -- the session ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    w = Walk(tmp_path_factory.mktemp("drills"))
    try:
        w.start()
        w.kill("trajectory", ALL_NODES, ("setpoint_timeout",), ("setpoint_timeout",))
        w.freeze("trajectory", FREEZE_S, ("setpoint_timeout",))
        # Just past the trajectory's phase freshness: it holds, then gets the backlog, stale on arrival.
        w.freeze("phase", PHASE_FREEZE_S, ())
        w.kill("phase", ALL_NODES, ())
        w.kill("period", frozenset(), ())
        w.can_fault("silence:node=4", 4, ("pcb_silent",))
        w.can_fault("corrupt_bytes:node=2", 2, ("frame_error",), seconds=0.5)
        w.can_fault("duplicate:node=6", 6, ("counter_error",), seconds=0.5)
        w.can_fault("delay:node=1,ms=200", 1, ("pcb_silent",))
        w.bad_inputs()
        w.kill("bridge", ALL_NODES, ())
        w.kill("recorder", frozenset(), ())
        w.fill_disk()
    finally:
        w.exit_code = w.stop()
        w.sim_counts = dict(w.sim.counts) if w.sim is not None else {}
        w.sim_overruns = w.sim._timer.overruns if w.sim is not None else None
    w.recorded = read_recording(w.record)
    print_table(w)
    return w


def drill_results(w: Walk) -> list[dict]:
    rec = w.recorded
    out = []
    ends = [d.t_start_ns for d in w.drills[1:]] + [2**63]
    for d, t_end in zip(w.drills, ends, strict=True):
        gaps, reacts, silences = {}, {}, []
        for node in sorted(d.nodes):
            found = hold_after(rec.frames.get(node, []), d.t_start_ns)
            if found is not None:
                gaps[node], reacts[node] = found
        for frames in rec.frames.values():  # the longest time any joint got no setpoint frame at all
            before = [t for t, *_ in frames if t < d.t_start_ns][-1:]
            times = before + [t for t, *_ in frames if d.t_start_ns <= t <= d.t_resumed_ns]
            silences += [(b - a) / 1e9 for a, b in itertools.pairwise(times)]
        recorded = {f.code for f in rec.faults if d.t_start_ns <= f.stamp_ns < t_end and f.active}
        out.append({"drill": d.name, "held_nodes": sorted(gaps), "max_gap_ms": max(gaps.values(), default=0) * 1e3,
                    "max_react_ms": max(reacts.values(), default=0) * 1e3,
                    "max_bus_silence_ms": max(silences, default=0) * 1e3,
                    "clear_s": (d.t_clear_ns - d.t_start_ns) / 1e9, "recover_s": (d.t_resumed_ns - d.t_clear_ns) / 1e9,
                    "faults_recorded": sorted(recorded),
                    "faults_live": sorted(d.live_faults), **d.notes})
    return out


def print_table(w: Walk) -> None:
    for row in drill_results(w):
        print(json.dumps(row, default=str))
    print(json.dumps({"files": [p.name for p in w.recorded.files], "messages": w.recorded.n_messages,
                      "invalid": len(w.recorded.invalid), "not_json": len(w.recorded.not_json),
                      "not_json_examples": w.recorded.not_json[:3], "sim": w.sim_counts,
                      "sim_timer_overruns": w.sim_overruns,
                      "tap_setpoint_frames": len(w.tap.frames)}))
    # What the recording still lacks after all drills (kill -9 and disk full of the recorder included).
    from recorder.reader import read_series

    _messages, check = read_series(list(w.recorded.files))
    print(json.dumps({"seq_gaps_by_key": check.gaps_by_key(), "copies": sum(check.copies.values())}))


# -- the verdicts -------------------------------------------------------------------------------------
def test_no_setpoint_outside_limits_reaches_the_bus(walk):
    cfg, n = walk.cfg, 0
    limits = {cfg.node_id(leg, j): cfg.limits(j) for leg, j in keys.ALL_JOINTS}
    for node, frames in walk.recorded.frames.items():
        lim = limits[node]
        for t, _mode, pos, vel in frames:
            assert lim.position_min <= pos <= lim.position_max, f"node {node} at {t}: {pos} rad recorded"
            assert abs(vel) <= lim.velocity_max, f"node {node} at {t}: {vel} rad/s recorded"
            n += 1
    with walk.tap.lock:
        tapped = [m for _t, m in walk.tap.frames]
    for msg in tapped:  # the bus itself, also while the recorder or the bridge was down
        frame = protocol.decode(msg)
        lim = limits[frame.node]
        assert lim.position_min <= frame.signals["position"] <= lim.position_max, frame
        assert abs(frame.signals["velocity"]) <= lim.velocity_max, frame
    assert walk.sim_counts["rx_unsafe"] == 0, "a PCB received a setpoint outside its limits"
    assert n > 10_000 and len(tapped) > 10_000


def _drills(walk, prefix: str) -> list[Drill]:
    found = [d for d in walk.drills if d.name.startswith(prefix)]
    assert found, f"drill {prefix!r} did not run"
    return found


@pytest.mark.parametrize("prefix", ["kill -9 trajectory", "SIGSTOP trajectory", "SIGSTOP phase", "kill -9 phase",
                                    "CAN silence",
                                    "CAN corrupt_bytes", "CAN duplicate", "CAN delay"])
def test_affected_joints_are_held_within_the_watchdog_period(walk, prefix):
    (drill,) = _drills(walk, prefix)
    for node in sorted(drill.nodes):
        found = hold_after(walk.recorded.frames.get(node, []), drill.t_start_ns)
        assert found is not None, f"{drill.name}: {node_name(walk.cfg, node)} never held"
        gap_s, react_s = found
        assert gap_s <= HOLD_BOUND_S, f"{drill.name}: {node_name(walk.cfg, node)} held {gap_s * 1e3:.0f} ms " \
                                      "after its last track setpoint"
        assert react_s <= REACT_BOUND_S, f"{drill.name}: {node_name(walk.cfg, node)} held {react_s * 1e3:.0f} ms " \
                                         "after the injection"


@pytest.mark.parametrize("prefix", ["kill -9", "SIGSTOP", "CAN", "NaN", "recording disk full"])
def test_each_drill_publishes_its_fault_and_clears_it(walk, prefix):
    for drill in _drills(walk, prefix):
        recorded = {f.code for f in walk.recorded.faults if f.stamp_ns >= drill.t_start_ns and f.active}
        # A fault the recorder publishes while it cannot record, or one published while it is down,
        # cannot be in the recording: those are checked as seen live.
        seen = drill.live_faults if drill.name in ("kill -9 recorder", "recording disk full") else recorded
        assert set(drill.faults) <= seen, f"{drill.name}: expected {drill.faults}, got {sorted(seen)}"
        for code in drill.cleared:
            assert any(f.code == code and not f.active and f.stamp_ns >= drill.t_start_ns
                       for f in walk.recorded.faults), f"{drill.name}: {code} never cleared"


def test_killed_processes_restart_and_nothing_else_crashes(walk):
    log = walk.log
    exited = re.findall(r'event="process exited, restarting" process=(\w+) exit_code=(-?\d+)', log)
    assert sorted(exited) == sorted((n, "-9") for n in ("trajectory", "phase", "period", "bridge", "recorder")), exited
    for drill in _drills(walk, "kill -9"):
        old, new = drill.notes["pids"]
        assert new != old
    assert walk.exit_code in (0, 1), log[-3000:]  # 1: the recorder says some messages were not recorded


def test_bad_inputs_are_dropped_and_counted(walk):
    (drill,) = _drills(walk, "NaN")
    assert drill.notes["restarts_during"] == 0
    def most(service: str, key: str) -> int:  # over every health message: a restart resets the counters
        return max((h["counters"].get(f"malformed:{key}", 0) for h in walk.recorded.health
                    if h["service"] == service), default=0)

    expected = [("bridge", keys.joint_setpoint("left", "knee_flexion")),
                ("phase", keys.joint_state("right", "hip_flexion")),
                ("trajectory", keys.gait_phase("left")), ("trajectory", keys.GAIT_PERIOD),
                ("period", keys.PILOT_COMMAND), ("period", keys.PILOT_PROFILE)]
    for service, key in expected:
        assert most(service, key) >= 20, (service, key)


def test_full_recording_disk_is_survived(walk):
    (drill,) = _drills(walk, "recording disk full")
    assert drill.notes["pid_unchanged"], "the recorder crashed on the full disk"
    # The walk went on while nothing could be written: track frames all along on the tap.
    with walk.tap.lock:
        during = [protocol.decode(m) for t, m in walk.tap.frames if drill.t_start_ns <= t <= drill.t_clear_ns]
    tracked = {f.node for f in during if protocol.MODE_NAMES[f.signals["mode"]] == "track"}
    assert tracked == ALL_NODES


def test_the_trajectory_never_jumps_through_any_drill(walk):
    """Across every hold, release, restart and stall of the drills, the trajectory's own setpoints
    never move a joint faster than its velocity limit (tests/helpers/continuity.py); what the bridge
    step-limited is counted, and is the stalls' doing."""
    messages = [m for path in series(walk.record) for m in read_all(path)[0]]
    found = jumps(messages, walk.cfg)
    assert not found, [f"{walk.drill_at(j.stamp_ns)}: {j}" for j in found[:8]]
    bridge = [json.loads(m.data) for m in messages if m.key == keys.health("bridge")]
    print(json.dumps({"step_limited": bridge[-1]["counters"].get("step_limited", 0) if bridge else None,
                      "stalls": stalls(messages, walk.cfg)}))


def test_recording_is_intact(walk):
    rec = walk.recorded
    # Killed recorder (file cut at its last chunk), failed write (cut at the limit), restarts: a series.
    assert len(rec.files) >= 3, [p.name for p in rec.files]
    assert rec.invalid == [], rec.invalid[:5]
    assert all("malformed=true" in m for m in rec.not_json), rec.not_json[:5]
    full = _drills(walk, "recording disk full")[0]
    wall = time.time_ns() - time.monotonic_ns()  # the drills' times are monotonic, file times wall-clock
    for path, result in zip(rec.files, rec.scans, strict=True):
        # The file the full disk cut may hold its header alone, where the limit fell before its first
        # chunk (a recorder restarted just before), and so may a file the recorder opened while the
        # limit still held (its header fit, its first chunk did not): what they held back went into
        # the next file, which the loss checks cover.
        during = full.t_start_ns + wall <= path.stat().st_mtime_ns <= full.t_clear_ns + wall + 500_000_000
        header_only = bool(result.metadata) and (path.name == full.notes["cut_file"] or during)
        assert result.channels or header_only, f"{path.name}: nothing readable"
    assert rec.scans[-1].complete, "the last file was not finished"
    # The first file still holds the start of the walk: a restarted recorder must not overwrite it.
    first_drill = walk.drills[0]
    assert any(t < first_drill.t_start_ns for frames in rec.frames.values() for t, *_ in frames)
    assert rec.n_messages > 30_000  # ~30 s of the loop at well over 1 000 messages a second
