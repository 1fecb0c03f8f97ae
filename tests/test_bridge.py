"""The CAN bridge against simulated PCBs on real python-can buses, the same cases on every interface.

No timed pass/fail beyond generous safety bounds: holds within 150 ms (watchdog 50 ms), stop frames
within 100 ms. Every case ends by decoding every setpoint frame seen on the bus against the limits.
"""

import itertools
import math
import socket
import subprocess
import threading
import time

import pytest
from conftest import exo_cmd, run_exo, set_args
from helpers.can_rig import INTERFACES, Rig, leg_nodes, node_of, wait_for

from bridge_can import protocol
from bridge_can.protocol import FrameKind
from bridge_can.safety import CLAMPED, NONFINITE, STALE, STEP_LIMITED, check_setpoint, step_window_s
from shared import keys
from shared.config import load_config
from shared.estop_line import EstopLine, send_estop, socket_path
from shared.messages import JointSetpoint, now_ns

HOLD_BOUND_S = 0.150
STOP_BOUND_S = 0.100


@pytest.fixture(params=INTERFACES)
def make_rig(request, router, cfg, overrides):
    rigs: list[Rig] = []

    def make(mode="track", faults=()):
        rig = Rig(request.param, cfg, overrides, mode, list(faults))
        rigs.append(rig)
        return rig.start()

    yield make
    for rig in rigs:
        rig.close()


class Streamer:
    """Setpoints for all six joints at 100 Hz from a thread, as the trajectory service would send."""

    def __init__(self, rig: Rig, positions=None) -> None:
        self.rig, self.positions = rig, positions or {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            for leg, joint in keys.ALL_JOINTS:
                self.rig.setpoint(leg, joint, self.positions.get((leg, joint), 0.05))

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def modes(seen):
    return [protocol.MODE_NAMES[s.frame.signals["mode"]] for s in seen]


def test_states_and_raw_frames_reach_zenoh(make_rig):
    rig = make_rig("replay")
    rx, tx, phases = [], [], []
    rig.tester.subscribe(keys.CAN_RX, lambda m, k: rx.extend(m.frames))
    rig.tester.subscribe(keys.CAN_TX, lambda m, k: tx.extend(m.frames))
    rig.tester.subscribe(keys.ALL_SIM_PHASES, lambda m, k: phases.append(m))
    counts = {lj: 0 for lj in keys.ALL_JOINTS}

    def count(m, _k):
        counts[(m.leg, m.joint)] += 1

    rig.tester.subscribe(keys.ALL_JOINT_STATES, count)
    time.sleep(1.0)
    assert all(n >= 5 for n in counts.values()), counts  # rates.sim_joint_hz per joint; rates are the benchmark's job
    assert {"State", "Heartbeat"} <= {f.name for f in rx}
    assert {f.name for f in tx} == {"Setpoint"}  # no setpoints arrive: the bridge holds every joint
    assert all(f.data_hex and f.dlc == len(f.data_hex) // 2 for f in rx[:50])
    positions = {lj: s.position_rad for lj, s in rig.states.items()}
    assert all(abs(p) < 2.0 for p in positions.values())
    assert {p.leg for p in phases} == {"left", "right"} and all(p.valid and p.uncertainty == 0 for p in phases)
    holds = rig.observer.of(FrameKind.SETPOINT)
    assert holds and set(modes(holds)) == {"hold"}
    assert rig.assert_every_setpoint_frame_safe() > 0


def test_setpoint_checks_and_timeout_hold(make_rig):
    rig = make_rig("track")
    cfg = rig.cfg
    leg, joint = "left", "knee_flexion"
    node, lim = node_of(cfg, leg, joint), cfg.limits(joint)
    step = math.radians(cfg.bridge.max_step_deg)
    # Out of range and far away: clamped to the limit, approached in bounded steps.
    def tracked():
        return [s for s in rig.observer.of(FrameKind.SETPOINT, {node}) if modes([s]) == ["track"]]

    deadline = time.monotonic() + 10
    stamps: list[int] = []
    # Until a frame sits at the limit (within what is asserted below): a bounded step can also land
    # within 1e-3 of it on the way (a full run once stopped there, at 1.919 of 1.9199 rad).
    while time.monotonic() < deadline and not any(
            s.frame.signals["position"] > lim.position_max - 2e-4 for s in tracked()[-3:]):
        stamps.append(now_ns())
        rig.setpoint(leg, joint, 3.0, velocity=100.0, stamp_ns=stamps[-1])
        time.sleep(0.01)
    assert wait_for(lambda: rig.faults("setpoint_clamped", leg=leg) and rig.faults("setpoint_step_limited", leg=leg))
    track = tracked()
    assert len(track) >= 5
    pos = [s.frame.signals["position"] for s in track]
    assert max(pos) == pytest.approx(lim.position_max, abs=2e-4)
    every = rig.observer.of(FrameKind.SETPOINT, {node})  # a hold (at the measured position) may come between
    # Each step within max_step_deg, or the velocity limit over the time it spans (the frames'
    # spacing, or their setpoints' stamps' when longer: at most the longest gap this test left between
    # two), never more than the step window; 2 ms of slack for the observer's own receive stamps.
    window = step_window_s(cfg.rates.control_hz)
    stamp_gap_s = max(b - a for a, b in itertools.pairwise(stamps)) / 1e9
    assert all(abs(b.frame.signals["position"] - a.frame.signals["position"])
               <= max(step, lim.velocity_max * min(max(b.t - a.t + 0.002, stamp_gap_s), window)) + 2e-4
               for a, b in itertools.pairwise(every) if modes([a, b]) == ["track", "track"])
    assert all(abs(s.frame.signals["velocity"]) <= lim.velocity_max for s in track)
    # The PCB follows, while it is sent setpoints (a pause is a timeout: held where it then is).
    def follows() -> bool:
        rig.setpoint(leg, joint, 3.0, velocity=100.0)
        return rig.states[(leg, joint)].position_rad > lim.position_max - 0.2

    assert wait_for(follows, 5, step=0.01)
    # Then held (the timeout), so no answer to a good setpoint is still on its way below.
    assert wait_for(lambda: modes(rig.observer.of(FrameKind.SETPOINT, {node})[-1:]) == ["hold"], 2)
    # Stale (older than setpoint_max_age_ms) and non-finite: nothing is sent for them.
    t_bad = time.monotonic()
    old = now_ns() - int(cfg.bridge.setpoint_max_age_ms * 3e6)
    for _ in range(3):
        rig.setpoint(leg, joint, 1.0, stamp_ns=old)
        rig.raw_setpoint.put(b'{"stamp_ns":%d,"source":"t","seq":0,"leg":"left","joint":"knee_flexion",'
                             b'"position_rad":null,"velocity_rad_s":0.0,"mode":"track"}' % now_ns())
    assert wait_for(lambda: rig.faults("setpoint_stale", leg=leg))
    assert wait_for(lambda: (rig.bridge_health(f"malformed:{keys.joint_setpoint(leg, joint)}") or 0) >= 3)
    assert set(modes(rig.observer.of(FrameKind.SETPOINT, {node}, since=t_bad))) <= {"hold"}
    # Setpoint timeout: one tracking frame answers the last setpoint (on a loaded machine it can reach
    # the bus well after the put), then the joint is held within the timeout and a watchdog period.
    t_last = time.monotonic()
    rig.setpoint(leg, joint, 1.5)
    timeout_s = cfg.bridge.setpoint_timeout_ms / 1e3
    assert wait_for(lambda: "hold" in modes(rig.observer.of(FrameKind.SETPOINT, {node}, since=t_last + timeout_s)), 2)
    after = rig.observer.of(FrameKind.SETPOINT, {node}, since=t_last)
    seen = modes(after)
    assert seen.count("track") <= 1, seen
    answer = after[seen.index("track")] if "track" in seen else None
    holds = [s for s in after if answer is None or s.t > answer.t]
    assert holds and set(modes(holds)) == {"hold"}, seen
    start = t_last if answer is None else answer.t
    assert holds[0].t - start < HOLD_BOUND_S or rig.stalled(start, holds[0].t), (
        f"hold {holds[0].t - start:.3f} s after the last setpoint, no stall recorded")
    assert wait_for(lambda: rig.faults("setpoint_timeout", leg=leg))
    assert rig.assert_every_setpoint_frame_safe() > 50


def test_estop_broadcasts_stop_and_latches_until_stand(make_rig):
    rig = make_rig("track")
    command = rig.tester.publisher(keys.PILOT_COMMAND)
    left = leg_nodes(rig.cfg, "left")
    with Streamer(rig):
        assert wait_for(lambda: "track" in modes(rig.observer.of(FrameKind.SETPOINT, left)))
        t_estop = time.monotonic()
        command.put(mode="estop")
        assert wait_for(lambda: rig.observer.of(FrameKind.STOP, since=t_estop), 2)
        stop = rig.observer.of(FrameKind.STOP, since=t_estop)[0]
        assert stop.frame.signals["command"] == protocol.STOP_COMMANDS["stop"]
        assert stop.t - t_estop < STOP_BOUND_S, f"stop frame after {stop.t - t_estop:.3f} s"
        time.sleep(0.3)
        command.put(mode="walk", speed_m_s=0.5)  # does not release the latch
        time.sleep(0.2)
        assert modes(rig.observer.of(FrameKind.SETPOINT, since=stop.t + 0.02)) == []
        assert len(rig.observer.of(FrameKind.STOP, since=t_estop)) >= 3  # repeated while latched
        assert wait_for(lambda: rig.faults("estop")) and rig.faults("estop")[0].severity == "stop"
        assert wait_for(lambda: rig.sim is None or rig.sim.stopped, 1)
        t_stand = time.monotonic()
        command.put(mode="stand")
        assert wait_for(lambda: any(s.frame.signals["command"] == 0 for s in rig.observer.of(FrameKind.STOP,
                                                                                              since=t_stand)), 2)
        assert wait_for(lambda: rig.faults("estop", active=False))
        assert wait_for(lambda: "track" in modes(rig.observer.of(FrameKind.SETPOINT, left, since=t_stand)), 2)
    assert rig.assert_every_setpoint_frame_safe() > 0


def test_estop_line_stops_at_once_and_takes_nothing_else(make_rig):
    """The bridge's e-stop line (shared/estop_line.py): a datagram `estop` latches like the Zenoh
    command; any other word is refused and counted, so the line can never release or drive."""
    rig = make_rig("track")
    path = socket_path(rig.cfg.bridge.estop_socket, rig.cfg.zenoh.connect)
    left = leg_nodes(rig.cfg, "left")
    with Streamer(rig):
        assert wait_for(lambda: "track" in modes(rig.observer.of(FrameKind.SETPOINT, left)))
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(b"stand", str(path))  # not a stop: refused
        assert wait_for(lambda: rig.bridge_health("estop_line_rejected") == 1, 3)
        assert not rig.observer.of(FrameKind.STOP) and not rig.bridge_health("estop_latched")
        t_estop = time.monotonic()
        assert send_estop(path)
        assert wait_for(lambda: rig.observer.of(FrameKind.STOP, since=t_estop), 2)
        stop = rig.observer.of(FrameKind.STOP, since=t_estop)[0]
        assert stop.frame.signals["command"] == protocol.STOP_COMMANDS["stop"]
        assert stop.t - t_estop < STOP_BOUND_S, f"stop frame after {stop.t - t_estop:.3f} s"
        assert wait_for(lambda: rig.faults("estop")) and "estop-line" in rig.faults("estop")[0].message
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(b"release", str(path))
        assert wait_for(lambda: rig.bridge_health("estop_line_rejected") == 2, 3)
        assert rig.bridge_health("estop_latched") == 1, "only a stand command over Zenoh releases"
        assert rig.bridge_health("estop_line") == 1
        assert modes(rig.observer.of(FrameKind.SETPOINT, since=stop.t + 0.02)) == []


def test_estop_line_end_without_a_bridge(tmp_path):
    assert not send_estop(tmp_path / "none.sock"), "no socket: nobody to tell"
    calls: list[str] = []
    line = EstopLine(tmp_path / "line.sock", lambda: calls.append("estop"), lambda d: calls.append(d.decode()))
    line.start()
    assert send_estop(tmp_path / "line.sock")
    assert wait_for(lambda: calls == ["estop"], 2)
    successor = EstopLine(tmp_path / "line.sock", lambda: None, lambda d: None)  # a restarted bridge
    line.close()
    assert (tmp_path / "line.sock").exists(), "closing must not remove a successor's socket"
    successor.close()
    assert not (tmp_path / "line.sock").exists()
    assert not send_estop(tmp_path / "line.sock")


# Injected PCB faults, one after another, each on one node: (spec, expected fault code).
FAULT_SCHEDULE = [
    ("silence:node=4", "pcb_silent"),
    ("status:node=2", "pcb_status"),
    ("corrupt_counter:node=6", "counter_error"),
    ("duplicate:node=1", "counter_error"),
    ("corrupt_bytes:node=5", "frame_error"),
    ("corrupt_length:node=3", "frame_error"),
    ("delay:node=4,ms=400", "pcb_silent"),
    ("drop:node=2,p=0.5", "counter_error"),
]
FIRST_AT_S, WINDOW_S, EVERY_S = 3.0, 0.4, 1.1
LATE_S = 3.0  # how late a stalled rig's fault still counts for its window (no window repeats its node and code sooner)


def scheduled_faults() -> list[str]:
    return [f"{spec},start={FIRST_AT_S + i * EVERY_S:g},for={WINDOW_S:g}" for i, (spec, _) in enumerate(FAULT_SCHEDULE)]


def test_every_injected_fault_holds_its_leg_and_raises_a_fault(make_rig):
    rig = make_rig("track", scheduled_faults())
    cfg = rig.cfg
    joint_of = {node_of(cfg, leg, j): (leg, j) for leg, j in keys.ALL_JOINTS}
    with Streamer(rig):
        time.sleep(FIRST_AT_S + len(FAULT_SCHEDULE) * EVERY_S - rig_age(rig) + 1.0)
    origin = sim_started_at(rig)
    for i, (spec, code) in enumerate(FAULT_SCHEDULE):
        node = int(spec.split("node=")[1].split(",")[0])
        leg, joint = joint_of[node]
        # The episode this injection caused: raised during its window. A loaded machine may add
        # spurious silences of all nodes (the simulator starved); those fall outside the window.
        w0 = origin + FIRST_AT_S + i * EVERY_S
        w1 = w0 + WINDOW_S + 0.5
        of_joint = [(t, f) for t, f in list(rig.faults_seen) if f.code == code and f.leg == leg and f.joint == joint]
        # Raised in the window, or still active from before it (a starved start had raised it already:
        # the leg is held all the same, and a fault already up is not raised again), or raised later
        # where a process of the rig recorded that it could not run in between (the simulator injects
        # on its own late ticks, the bridge decodes late).
        before = [f for t, f in of_joint if t < w0 - 0.3]
        evidence = ([(t, f) for t, f in of_joint if w0 - 0.3 <= t <= w1]
                    or [(w0, f) for f in before[-1:] if f.active]
                    or [(t, f) for t, f in of_joint if w1 < t <= w1 + LATE_S and rig.stalled(w0, t)][:1])
        seen = [(round(t - w0, 3), f.code, f.active) for t, f in rig.faults_seen if f.joint == joint and f.leg == leg]
        assert evidence, f"{spec}: no {code} fault for {leg} {joint} in its window (nor later after a stall): {seen}"
        assert all(f.severity == "hold" for _, f in evidence)
        held = [s for s in rig.observer.of(FrameKind.SETPOINT, leg_nodes(cfg, leg), since=w0 - 0.3, until=w1)
                if modes([s]) == ["hold"]]
        assert {s.frame.node for s in held} == leg_nodes(cfg, leg), f"{spec}: not the whole leg held"
        # Between a raise and its clear, only holds reach the leg. (Zenoh drops messages when the
        # machine is overloaded, so an episode is checked where both of its messages arrived.)
        episodes = [(a, b) for a, b in fault_episodes(rig, code, leg, joint, w0 - 0.3) if a <= w1]
        for t_raise, t_clear in episodes:
            during = rig.observer.of(FrameKind.SETPOINT, leg_nodes(cfg, leg), since=t_raise + 0.02,
                                     until=t_clear - 0.02)
            assert set(modes(during)) <= {"hold"}, f"{spec}: tracking setpoints sent to a faulted leg"
        t_raise, t_clear = max(episodes, key=lambda e: e[1] - e[0]) if episodes else (w0, w0 + WINDOW_S)
        other = "right" if leg == "left" else "left"
        if not leg_faulted(rig, other, t_raise - 0.2, t_clear):  # the healthy leg keeps tracking (unless the
            # machine starved it too: a fault of its own, raised in the episode or still active from before)
            seen_other = [(round(t - t_raise, 3), f.code, f.joint, f.active) for t, f in list(rig.faults_seen)
                          if f.leg == other and t_raise - 2.0 <= t <= t_clear + 0.5]
            assert "track" in modes(rig.observer.of(FrameKind.SETPOINT, leg_nodes(cfg, other), since=t_raise,
                                                    until=t_clear)), (f"{spec}: the healthy leg stopped tracking",
                                                                      seen_other)
    assert wait_for(lambda: rig.bridge_health("legs_held") == 0, 3)
    assert rig.assert_every_setpoint_frame_safe() > 100


def leg_faulted(rig: Rig, leg: str, t0: float, t1: float) -> bool:
    """Whether a fault of `leg` was active at some time in [t0, t1]: raised in it, or raised before t0
    and not cleared by then (a starved start raises a leg's fault once; it stays up across episodes)."""
    active: set[tuple[str, str | None]] = set()
    for t, f in sorted(list(rig.faults_seen), key=lambda e: e[0]):
        if f.leg != leg or t > t1:
            continue
        if t >= t0 and f.active:
            return True
        if t < t0:
            (active.add if f.active else active.discard)((f.code, f.joint))
    return bool(active)


def fault_episodes(rig: Rig, code: str, leg: str, joint: str, after: float) -> list[tuple[float, float]]:
    """(raised, cleared) arrival times of one node's fault code, after `after`."""
    episodes, raised = [], None
    for t, f in list(rig.faults_seen):
        if t <= after or f.code != code or f.leg != leg or f.joint != joint:
            continue
        assert f.severity == "hold"
        if f.active and raised is None:
            raised = t
        elif not f.active and raised is not None:
            episodes.append((raised, t))
            raised = None
    return episodes


def sim_started_at(rig: Rig) -> float:
    """When the simulated PCBs started (their fault schedule's origin), time.monotonic() axis."""
    if rig.sim is not None:
        return rig.sim._start
    assert wait_for(lambda: "sim" in rig.health)
    h = rig.health["sim"]
    return h.stamp_ns / 1e9 - h.uptime_s


def rig_age(rig: Rig) -> float:
    """Seconds since the simulated PCBs started (their fault schedule's origin), from the sim's health."""
    h = rig.health.get("sim")
    return 0.0 if h is None else h.uptime_s


def test_check_setpoint_paths():
    cfg = load_config(environ={})
    lim, b = cfg.limits("hip_flexion"), cfg.bridge
    t = now_ns()
    ok = check_setpoint(0.1, 0.5, t, t, 0.1, lim, b)
    assert ok.send and ok.reasons == [] and (ok.position_rad, ok.velocity_rad_s) == (0.1, 0.5)
    assert check_setpoint(math.nan, 0.0, t, t, 0.1, lim, b).reasons == [NONFINITE]
    assert not check_setpoint(0.1, math.inf, t, t, 0.1, lim, b).send
    stale = check_setpoint(0.1, 0.0, t - int(b.setpoint_max_age_ms * 1.1e6), t, 0.1, lim, b)
    assert not stale.send and stale.reasons == [STALE]
    assert not check_setpoint(0.1, 0.0, t + int(b.setpoint_max_age_ms * 1.1e6), t, 0.1, lim, b).send
    high = check_setpoint(5.0, 99.0, t, t, lim.position_max, lim, b)
    assert high.send and high.reasons == [CLAMPED]
    assert (high.position_rad, high.velocity_rad_s) == (lim.position_max, lim.velocity_max)
    jump = check_setpoint(1.0, 0.0, t, t, 0.0, lim, b)
    assert jump.reasons == [STEP_LIMITED] and jump.position_rad == pytest.approx(math.radians(b.max_step_deg))
    # A frame 9 ms after the previous one may move as far as the velocity limit allows (hip 400 °/s:
    # 3.6°), not only 3°; after a long pause the per-frame bound holds again.
    late = check_setpoint(math.radians(3.5), 0.0, t, t, 0.0, lim, b, since_last_s=0.009)
    assert late.reasons == [] and late.position_rad == pytest.approx(math.radians(3.5))
    after_pause = check_setpoint(1.0, 0.0, t, t, 0.0, lim, b, since_last_s=5.0)
    assert after_pause.reasons == [STEP_LIMITED]
    assert after_pause.position_rad == pytest.approx(lim.velocity_max * step_window_s(500.0))
    # At 100 Hz setpoints a frame 12 ms late (a fast knee: 6.8 rad/s, 4.7 deg) is within the bound;
    # a pause of 5 s is not (two periods: 20 ms at most).
    knee = cfg.limits("knee_flexion")
    window = step_window_s(100.0)
    assert window == pytest.approx(0.020)
    fast = check_setpoint(6.8 * 0.012, 0.0, t, t, 0.0, knee, b, since_last_s=0.012, window_s=window)
    assert fast.reasons == [] and fast.position_rad == pytest.approx(6.8 * 0.012)
    paused = check_setpoint(1.0, 0.0, t, t, 0.0, knee, b, since_last_s=5.0, window_s=window)
    assert paused.reasons == [STEP_LIMITED] and paused.position_rad == pytest.approx(knee.velocity_max * window)


def test_virtual_nan_setpoint_and_bus_failure_reconnect(router, cfg, overrides):
    """In-process only: a NaN handed to the bridge directly, and the bridge's own bus closed under it."""
    rig = Rig("virtual", cfg, overrides, "track", []).start()
    try:
        bridge = rig.bridge
        node = node_of(rig.cfg, "left", "hip_flexion")
        t0 = time.monotonic()
        nan = JointSetpoint(stamp_ns=now_ns(), source="t", seq=0, leg="left", joint="hip_flexion",
                            position_rad=math.nan, velocity_rad_s=0.0)
        bridge.on_setpoint(nan, keys.joint_setpoint("left", "hip_flexion"))
        assert bridge.core.counters["rejected"] == 1
        assert wait_for(lambda: rig.faults("setpoint_nonfinite"))
        assert "track" not in modes(rig.observer.of(FrameKind.SETPOINT, {node}, since=t0))
        bridge.bus.shutdown()  # the interface goes away under the bridge
        assert wait_for(lambda: rig.faults("bus_error"), 3)
        assert wait_for(lambda: rig.faults("bus_error", active=False), 5), "bus never reopened"
        t_back = time.monotonic()
        assert wait_for(lambda: rig.observer.of(FrameKind.SETPOINT, {node}, since=t_back), 2), "holds not resumed"
        assert bridge.node.counters["reconnects"] >= 1
        rig.assert_every_setpoint_frame_safe()
    finally:
        rig.close()


def test_bridge_process_survives_a_missing_bus(router, cfg, overrides):
    """An interface that cannot be opened: the process keeps retrying and reports, never crash-loops."""
    faults = []
    from shared.node import Node

    with Node("tester", cfg) as node:
        node.subscribe(keys.FAULT, lambda m, k: faults.append(m))
        bad = {**overrides, "can.interface": "socketcan", "can.channel": "exo-no-such-can"}
        child = subprocess.Popen(exo_cmd(*set_args(bad), "bridge", "--duration", "2.5"), stderr=subprocess.PIPE,
                                 text=True)
        try:
            assert child.wait(20) == 0, child.stderr.read()
        finally:
            if child.poll() is None:
                child.kill()
        assert any(f.code == "bus_error" and f.source == "bridge" for f in faults)


def test_exo_sim_rejects_bad_fault_spec():
    result = run_exo("sim", "pcb", "--fault", "explode:node=1", "--duration", "0.1", timeout=60)
    assert result.returncode == 2 and "unknown fault" in result.stderr


def test_joint_state_stamp_is_the_frames_arrival_not_when_it_was_read():
    from bridge_can.bridge import arrival_ns

    msg = protocol.encode_state(1, 0.0, 0.0, 0, 0)
    wall, mono = time.time(), now_ns()
    msg.timestamp = wall - 0.030  # read 30 ms after the kernel received it
    stamp = arrival_ns(msg)
    late_ns = (now_ns() - mono) + (time.time() - wall) * 1e9  # both clocks' time spent since
    assert abs(stamp - (mono - 30e6)) <= late_ns + 1e6
    msg.timestamp = 12.5  # an adapter counting from its power-on: not a wall-clock stamp
    before = now_ns()
    assert before <= arrival_ns(msg) <= now_ns()
