"""The joint-PCB simulator on a real virtual bus: replay of real cycles, tracking, stop, fault injection."""

import gc
import itertools
import math
import random
import time
import uuid

import can
import numpy as np
import pytest
from conftest import SCHREIBER, exo_cmd, needs_data, set_args
from helpers.can_rig import BusObserver, wait_for

from bridge_can import protocol
from bridge_can.bus import open_bus
from bridge_can.protocol import FrameKind
from bridge_can.sim.faults import FaultSpec
from bridge_can.sim.motion import ReplayMotion, load_replay_table, select_cycle
from bridge_can.sim.pcb import PcbSimulator
from shared import keys
from shared.config import load_config
from shared.gaitdata.table import joint_curves, load_tables
from shared.messages import STATUS_HOLDING, STATUS_OVERCURRENT


@pytest.fixture
def vcfg(overrides):
    return load_config(overrides={**overrides, "can.channel": f"sim-{uuid.uuid4().hex}"}, environ={})


@pytest.fixture
def bus_pair(vcfg):
    """(simulator bus, observer bus with an observer) on one private virtual channel."""
    sim_bus, obs_bus = open_bus(vcfg.can), open_bus(vcfg.can)
    observer = BusObserver()
    notifier = can.Notifier(obs_bus, [observer], timeout=0.1)
    yield sim_bus, obs_bus, observer
    notifier.stop()
    sim_bus.shutdown()
    obs_bus.shutdown()


@needs_data(SCHREIBER)
def test_replay_follows_the_table_cycle(vcfg):
    df = load_tables([SCHREIBER])
    cycle = select_cycle(df[df["subject_id"] == "2014007"].reset_index(drop=True), speed_m_s=1.3)
    assert cycle.subject_key == "schreiber2019/2014007" and cycle.speed_m_s == pytest.approx(1.33, abs=0.02)
    assert cycle.profile == {"age_years": 54.0, "sex": "F", "height_m": pytest.approx(1.69), "mass_kg": 65.0}
    rows = df[(df["subject_id"] == "2014007") & (df["condition"] == "C5")]
    left = joint_curves(rows[rows["leg"] == "L"], "knee_flexion")[0]
    motion = ReplayMotion(cycle)
    T = motion.period_s
    assert pytest.approx(rows["stride_time_s"].mean()) == T
    drift = (left[-1] - left[0]) * np.linspace(0, 1, 101)
    for pct in (0, 13, 50, 77):
        pos, _ = motion.sample("left", "knee_flexion", pct / 100 * T)
        assert pos == pytest.approx(math.radians(left[pct] - drift[pct]), abs=1e-9)
    # Periodic, continuous at heel strike, velocity = the derivative of position.
    a, _ = motion.sample("left", "knee_flexion", T - 1e-6)
    b, _ = motion.sample("left", "knee_flexion", T + 1e-6)
    assert abs(a - b) < 1e-4
    p0, v = motion.sample("left", "hip_flexion", 0.3 * T)
    p1, _ = motion.sample("left", "hip_flexion", 0.3 * T + 1e-3)
    assert v == pytest.approx((p1 - p0) / 1e-3, rel=0.05, abs=0.02)
    assert motion.phase("right", 0.0) == 0.5


@needs_data(SCHREIBER)
def test_default_subject_is_self_selected_speed_of_first_complete_subject(vcfg):
    cycle = select_cycle(*load_replay_table(vcfg)[:1])
    assert cycle.subject_key == "schreiber2019/2014001"
    assert cycle.speed_m_s == pytest.approx(1.39, abs=0.01)  # condition C4
    with pytest.raises(ValueError, match="no cycle"):
        select_cycle(load_replay_table(vcfg)[0], subject="nobody")


def test_synthetic_cycles_when_no_real_data(vcfg, tmp_path, monkeypatch):
    pytest.importorskip("shared.gaitdata.synth")
    monkeypatch.setenv("EXO_DATA_DIR", str(tmp_path))
    df, synthetic = load_replay_table(vcfg)
    assert synthetic and len(df)
    motion = ReplayMotion(select_cycle(df, synthetic=True))
    assert all(math.isfinite(motion.sample(leg, j, 0.37)[0]) for leg, j in keys.ALL_JOINTS)


@needs_data(SCHREIBER)
def test_replay_frames_on_the_bus_and_ground_truth_phase(vcfg, bus_pair, router):
    from shared.node import Node

    sim_bus, _, observer = bus_pair
    motion = ReplayMotion(select_cycle(*load_replay_table(vcfg)[:1]))
    phases = []
    with Node("sim", vcfg) as node, Node("tester", vcfg) as tester:
        tester.subscribe(keys.ALL_SIM_PHASES, lambda m, k: phases.append(m))
        time.sleep(0.2)
        sim = PcbSimulator(vcfg, sim_bus, "replay", motion, node=node).start()
        time.sleep(1.0)
        sim.stop()
    states = observer.of(FrameKind.STATE)
    nodes = {vcfg.node_id(leg, j) for leg, j in keys.ALL_JOINTS}
    assert {s.frame.node for s in states} == nodes
    per_node = len(states) / 6
    assert per_node > 0.4 * vcfg.rates.sim_joint_hz  # generous bound on a shared machine: rates are the bench's
    assert {s.frame.node for s in observer.of(FrameKind.HEARTBEAT)} == nodes
    counters = [s.frame.signals["counter"] for s in states if s.frame.node == 3]
    assert all((b - a) % 16 == 1 for a, b in itertools.pairwise(counters))
    knee = [s.frame.signals["position"] for s in states if s.frame.node == 3]
    assert max(knee) - min(knee) > math.radians(30)  # a real knee swing
    assert {p.leg for p in phases} == {"left", "right"} and all(0 <= p.phase < 1 and p.valid for p in phases)


def test_track_mode_follows_setpoints_and_stops(vcfg, bus_pair):
    sim_bus, obs_bus, observer = bus_pair
    sim = PcbSimulator(vcfg, sim_bus, "track").start()
    try:
        lim = vcfg.limits("knee_flexion")
        node = vcfg.node_id("right", "knee_flexion")
        for i in range(40):
            obs_bus.send(protocol.encode_setpoint(node, 0.8, 0.0, "track", i, lim))
            time.sleep(0.005)

        def knee():
            last = observer.of(FrameKind.STATE, {node})
            return last[-1].frame.signals["position"] if last else 0.0

        assert wait_for(lambda: abs(knee() - 0.8) < 0.01, 3)
        obs_bus.send(protocol.encode_stop("stop", 0))
        assert wait_for(lambda: sim.stopped, 1)
        frozen = knee()
        obs_bus.send(protocol.encode_setpoint(node, 0.2, 0.0, "track", 40, lim))
        time.sleep(0.1)
        assert knee() == pytest.approx(frozen, abs=3e-3)  # the same pose, two encoder readings (noise)
        assert observer.of(FrameKind.STATE, {node})[-1].frame.signals["status"] & STATUS_HOLDING
        assert observer.of(FrameKind.HEARTBEAT, {node})[-1].frame.signals["pcb_state"] == protocol.PCB_STATES["stopped"]
        obs_bus.send(protocol.encode_stop("release", 1))
        assert wait_for(lambda: not sim.stopped, 1)
        obs_bus.send(protocol.encode_setpoint(node, 0.2, 0.0, "track", 41, lim))
        assert wait_for(lambda: abs(knee() - 0.2) < 0.01, 3)
        assert sim.counts["rx_counter_errors"] == 0 and sim.counts["rx_invalid"] == 0
    finally:
        sim.stop()


def test_fault_injection_api(vcfg, bus_pair):
    sim_bus, _, observer = bus_pair
    sim = PcbSimulator(vcfg, sim_bus, "track").start()
    try:
        time.sleep(0.1)
        gc.collect()  # a full collection of this long-lived test process must not fall into the window
        for spec in ("silence:node=1,for=0.5", "status:node=2,for=0.5", "duplicate:node=3,for=0.5",
                     "corrupt_length:node=4,for=0.5", "corrupt_bytes:node=5,for=0.5", "drop:node=6,p=0.5,for=0.5"):
            sim.inject(spec)
        t0 = time.monotonic()
        time.sleep(0.55)
        window = [s for s in observer.frames if t0 + 0.03 < s.t < t0 + 0.45]
        by_id = {}
        for s in window:
            by_id.setdefault(s.msg.arbitration_id, []).append(s)
        assert 0x181 not in by_id and 0x701 not in by_id  # silenced
        assert all(s.frame.signals["status"] & STATUS_OVERCURRENT for s in by_id[0x182])
        dup = [s.frame.signals["counter"] for s in by_id[0x183]]
        assert any(a == b for a, b in itertools.pairwise(dup))
        assert all(s.frame is None and len(s.msg.data) == 6 for s in by_id[0x184])
        assert sum(s.frame is None for s in by_id[0x185]) > 0.9 * len(by_id[0x185])
        assert len(by_id[0x186]) < 0.8 * len(by_id[0x183]) / 2  # about half of node 3's undoubled rate
        # The faults end after their `for`: node 1 speaks again.
        assert wait_for(lambda: any(s.t > t0 + 0.55 and s.msg.arbitration_id == 0x181 for s in observer.frames))
        assert sim.counts["injected"] > 0
    finally:
        sim.stop()
    with pytest.raises(ValueError, match="unknown fault"):
        FaultSpec.parse("melt:node=1")
    with pytest.raises(ValueError, match="bad option"):
        FaultSpec.parse("drop:speed=3")


@needs_data(SCHREIBER)
def test_exo_sim_pcb_process_announces_the_replayed_pilot(router, cfg, overrides):
    import subprocess

    from shared.node import Node

    profiles, commands = [], []
    with Node("tester", cfg) as node:
        node.subscribe(keys.PILOT_PROFILE, lambda m, k: profiles.append(m))
        node.subscribe(keys.PILOT_COMMAND, lambda m, k: commands.append(m))
        child = subprocess.Popen(exo_cmd(*set_args({**overrides, "can.channel": f"p-{uuid.uuid4().hex}"}),
                                         "sim", "pcb", "--subject", "2014007", "--speed", "0.9", "--duration", "3"))
        try:
            assert child.wait(60) == 0
        finally:
            if child.poll() is None:
                child.kill()
    assert profiles and profiles[0].age_years == 54.0 and profiles[0].sex == "F" and profiles[0].source == "sim"
    assert commands and commands[0].mode == "walk" and commands[0].speed_m_s == pytest.approx(0.90, abs=0.02)


def test_drive_saturates_velocity_and_acceleration_and_reads_through_an_offset_encoder():
    from bridge_can.sim.motion import TrackMotion
    from shared.config import load_config

    lim = load_config(environ={}).limits("knee_flexion")
    offset, resolution = math.radians(2.0), math.radians(0.022)
    drive = TrackMotion(lim, 0.03, offset, math.radians(0.02), resolution, random.Random(1))
    assert drive.position_rad == pytest.approx(offset)  # standing upright reads the zero offset
    drive.target_rad = lim.position_max + offset  # a far step: saturation, never beyond the range
    velocities = []
    for _ in range(1000):
        drive.step(0.002)
        velocities.append(drive.velocity_rad_s)
    accel = np.diff([0.0, *velocities]) / 0.002
    assert max(velocities) == pytest.approx(lim.velocity_max)
    assert accel.max() <= lim.acceleration_max * (1 + 1e-9)
    assert drive.joint_rad <= lim.position_max and drive.position_rad == pytest.approx(drive.target_rad, abs=1e-6)
    readings = np.array([drive.read() for _ in range(2000)])
    assert np.allclose(readings / resolution, np.round(readings / resolution))  # quantised
    assert readings.std() == pytest.approx(math.radians(0.02), rel=0.2) and readings.mean() == pytest.approx(
        drive.position_rad, abs=resolution)
    drive.freeze()
    assert drive.velocity_rad_s == 0.0 and drive.target_rad == drive.position_rad
