"""The whole loop on SocketCAN: `exo up --sim --can socketcan:vcan0 --record`, every process real,
with `candump -L` from can-utils logging the bus as an independent witness; then an e-stop."""

from __future__ import annotations

import json
import math
import signal
import statistics
import subprocess
import time
from collections import defaultdict

import can
import pytest
from conftest import exo_cmd, set_args
from helpers.stderr_log import StderrLog

from bridge_can import protocol
from bridge_can.protocol import FrameKind
from recorder.reader import read_all
from shared import keys
from shared.config import load_config
from shared.messages import now_ns
from shared.node import Node

WALK_S = 8.0


def candump_frames(path) -> list[tuple[float, int, bytes]]:
    """(wall-clock s, id, data) of every line of a `candump -L` log: `(1700000000.123456) vcan0 123#0011`."""
    out = []
    for line in path.read_text().splitlines():
        stamp, _channel, frame = line.split()
        arbitration_id, _, data = frame.partition("#")
        out.append((float(stamp.strip("()")), int(arbitration_id, 16), bytes.fromhex(data)))
    return out


@pytest.fixture(scope="module")
def walk(tmp_path_factory, vcan0):
    """One session for the module: walk, e-stop, hold, stop; the recording and the candump log."""
    from conftest import free_port, overrides_for_port

    tmp = tmp_path_factory.mktemp("loop")
    overrides = {**overrides_for_port(free_port()), "record.dir": str(tmp / "rec"),
                 "pilot.state_file": str(tmp / "pilot.toml")}
    cfg = load_config(overrides=overrides, environ={})
    rec, dump_log = tmp / "run.mcap", tmp / "candump.log"
    with dump_log.open("w") as out:
        # An 8 MiB receive buffer: a candump descheduled on the one-CPU guest gets frames late, not lost.
        dump = subprocess.Popen(["candump", "-L", "-r", str(8 << 20), vcan0], stdout=out)
        up = subprocess.Popen(exo_cmd(*set_args(overrides), "up", "--sim", "--can", f"socketcan:{vcan0}",
                                      "--record", str(rec)), stderr=subprocess.PIPE, text=True)
        log = StderrLog(up)
        try:
            log.wait_for("all processes alive", timeout_s=120)
            time.sleep(WALK_S)
            with Node("pilot", cfg) as pilot:
                estop_ns, estop_wall = now_ns(), time.time()
                pilot.publisher(keys.PILOT_COMMAND).put(mode="estop")
                time.sleep(1.5)  # latched: stop frames repeated, joints held
        finally:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(timeout=90)
            finally:
                if up.poll() is None:
                    up.kill()
                time.sleep(0.3)
                dump.terminate()
                dump.wait(10)
    text = log.finish()
    messages, scan = read_all(rec)
    recorded: dict[str, list[dict]] = defaultdict(list)
    for m in messages:
        recorded[m.key].append(json.loads(m.data))
    return {"rc": up.returncode, "log": text, "scan": scan, "recorded": recorded, "cfg": cfg,
            "bus": candump_frames(dump_log), "estop_ns": estop_ns, "estop_wall": estop_wall}


def decoded(arbitration_id: int, data: bytes) -> protocol.Frame | None:
    try:
        return protocol.decode(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    except protocol.FrameError:
        return None


def test_walks_on_vcan0_every_joint_tracked_within_limits_and_recorded(walk):
    assert walk["rc"] == 0, walk["log"][-3000:]
    assert walk["scan"].complete
    recorded, cfg = walk["recorded"], walk["cfg"]
    for leg, joint in keys.ALL_JOINTS:
        for key in (keys.joint_state(leg, joint), keys.joint_setpoint(leg, joint)):
            assert recorded.get(key), f"nothing recorded on {key}"
    # (Trajectories are published on updates, a speed or pilot change: a short walk may have none.)
    for leg in keys.LEGS:
        assert recorded.get(keys.gait_phase(leg)), leg
    assert {keys.GAIT_PERIOD, keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.CAN_RX, keys.CAN_TX, keys.FAULT} <= set(
        recorded)
    by_node = {cfg.node_id(leg, j): (leg, j) for leg, j in keys.ALL_JOINTS}
    tracked = set()
    n = 0
    for _t, arbitration_id, data in walk["bus"]:
        found = protocol.classify(arbitration_id)
        if found is None or found[0] is not FrameKind.SETPOINT:
            continue
        frame = decoded(arbitration_id, data)
        assert frame is not None, f"undecodable setpoint frame on vcan0: {arbitration_id:x}#{data.hex()}"
        lim = cfg.limits(by_node[frame.node][1])
        assert lim.position_min <= frame.signals["position"] <= lim.position_max, frame
        assert abs(frame.signals["velocity"]) <= lim.velocity_max, frame
        if protocol.MODE_NAMES[frame.signals["mode"]] == "track":
            tracked.add(by_node[frame.node])
        n += 1
    assert n > 500, f"only {n} setpoint frames on the bus"
    assert tracked == set(keys.ALL_JOINTS), f"never tracked: {set(keys.ALL_JOINTS) - tracked}"


def test_candump_log_matches_the_recorded_setpoint_frames(walk):
    """can-utils saw, on the wire, the setpoint frames the bridge recorded on exo/can/tx: the same ids,
    and per node every recorded frame on the bus in the same order with the same bytes (so the same
    values). A recording may miss a batch when Zenoh drops under load (at most 1 % here); the bus
    never misses a recorded frame."""
    on_bus: dict[int, list[bytes]] = defaultdict(list)
    for _t, arbitration_id, data in walk["bus"]:
        found = protocol.classify(arbitration_id)
        if found is not None and found[0] is FrameKind.SETPOINT:
            on_bus[arbitration_id].append(data)
    recorded: dict[int, list[bytes]] = defaultdict(list)
    for batch in walk["recorded"][keys.CAN_TX]:
        assert batch["dropped"] == 0
        for f in batch["frames"]:
            if f["name"] == "Setpoint":
                recorded[f["arbitration_id"]].append(bytes.fromhex(f["data_hex"]))
    assert set(on_bus) == set(recorded) and len(recorded) == 6, (sorted(on_bus), sorted(recorded))
    for arbitration_id, frames in recorded.items():
        bus = on_bus[arbitration_id]
        it = iter(bus)
        missing = [i for i, frame in enumerate(frames) if not any(frame == seen for seen in it)]
        assert not missing, (f"id 0x{arbitration_id:x}: recorded frame {missing[0]} of {len(frames)} not on the "
                             f"bus in that order ({len(bus)} on the bus)")
        assert len(frames) >= 0.99 * len(bus), f"id 0x{arbitration_id:x}: {len(frames)} of {len(bus)} recorded"
        values = [decoded(arbitration_id, d).signals["position"] for d in frames[:50]]
        assert all(isinstance(v, float) for v in values)


def test_estop_puts_the_stop_frame_on_vcan0_and_the_joints_hold(walk):
    bus, t_estop = walk["bus"], walk["estop_wall"]
    stops = [(t, decoded(i, d)) for t, i, d in bus if i == protocol.BASE_ID[FrameKind.STOP] and t >= t_estop - 0.05]
    assert stops, "no stop frame on vcan0 after the e-stop"
    assert stops[0][1] is not None and stops[0][1].signals["command"] == protocol.STOP_COMMANDS["stop"]
    assert stops[0][0] - t_estop < 0.5, f"stop frame {stops[0][0] - t_estop:.3f} s after the e-stop"
    assert len(stops) >= 5, "stop frame not repeated while latched"
    t_stop = stops[0][0]
    after = [decoded(i, d) for t, i, d in bus if t > t_stop + 0.02 and (protocol.classify(i) or (None,))[0]
             is FrameKind.SETPOINT]
    assert not [f for f in after if f is not None and protocol.MODE_NAMES[f.signals["mode"]] == "track"], \
        "tracking setpoints on the bus after the stop frame"
    # The PCBs hold: once the stop frame is in, every joint's reported position stays within its
    # encoder's noise of where it stopped (the simulated encoder: white noise and quantisation).
    estop_ns, sim = walk["estop_ns"], walk["cfg"].sim
    within_rad = 8 * math.radians(sim.encoder_noise_deg) + math.radians(sim.encoder_resolution_deg)
    for leg, joint in keys.ALL_JOINTS:
        states = [m for m in walk["recorded"][keys.joint_state(leg, joint)] if m["stamp_ns"] > estop_ns + 300e6]
        assert len(states) >= 30, (leg, joint)
        positions = [m["position_rad"] for m in states]
        third = len(positions) // 3
        drift = statistics.fmean(positions[-third:]) - statistics.fmean(positions[:third])
        assert abs(drift) < 1e-3, f"{leg} {joint} drifts {drift:.4f} rad after the e-stop"
        held = statistics.median(positions)
        assert max(abs(p - held) for p in positions) < within_rad, f"{leg} {joint} moves after the e-stop"
    faults = walk["recorded"][keys.FAULT]
    assert any(f["code"] == "estop" and f["active"] for f in faults)
