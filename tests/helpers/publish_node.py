"""A real exo process for recorder tests: publishes a mix of typed, raw CAN and untyped messages.

    python publish_node.py ENDPOINT NAME SECONDS RATE_HZ [CACHE_S]

Every `RATE_HZ` tick it publishes the six joint states, both legs' phases and one CAN frame; every
tenth tick one trajectory and one untyped payload on a key outside the contract; every 50th tick a
malformed payload (schema violation) on `exo/pilot/command`. Its final `exo/health/NAME` message
carries `pub:<key>` for every key, the untyped and malformed ones included. With CACHE_S the joint
states and phases go out on the node's own advanced publishers with that cache (`record.cache_s`),
as the system's do; else on plain lossless (BLOCK) ones.
"""

import math
import sys
import time

import zenoh

from shared import keys
from shared.config import load_config
from shared.messages import RawCanFrame, now_ns
from shared.node import Node

endpoint, name, seconds, rate_hz = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
cache_s = float(sys.argv[5]) if len(sys.argv) > 5 else None
UNTYPED = f"exo/debug/{name}"
cfg = load_config(overrides={"zenoh.connect": [endpoint], "rates.health_hz": 20.0,
                             "record.cache_s": cache_s or 0.0}, environ={})
with Node(name, cfg) as node:
    states = {lj: node.publisher(keys.joint_state(*lj)) for lj in keys.ALL_JOINTS}
    phases = {leg: node.publisher(keys.gait_phase(leg)) for leg in keys.LEGS}
    can_rx = node.publisher(keys.CAN_RX)
    traj = node.publisher(keys.trajectory("left", "knee_flexion"))
    raw = node.session.declare_publisher(UNTYPED, congestion_control=zenoh.CongestionControl.BLOCK)
    bad = node.session.declare_publisher(keys.PILOT_COMMAND, congestion_control=zenoh.CongestionControl.BLOCK)
    # Lossless transport, so that tests can compare recorded counts with these counters exactly.
    # (The system's own publishers use DROP on purpose: under CPU starvation Zenoh sheds samples
    # before they ever reach the recorder; the recorder counts those as sequence `gaps`.)
    lossless = [node._health_pub, can_rx, traj] + ([] if cache_s else [*states.values(), *phases.values()])
    for typed in lossless:
        typed._pub = node.session.declare_publisher(typed.key, congestion_control=zenoh.CongestionControl.BLOCK)
    node.install_signal_handlers()
    time.sleep(0.3)  # let this session learn the routes before the first sample
    node.start_health()
    period, start, i = 1.0 / rate_hz, time.monotonic(), 0
    grid = [k / 20 for k in range(21)]
    while not node.stopping and time.monotonic() - start < seconds:
        t = time.monotonic() - start
        phase = (t / 1.1) % 1.0
        for (leg, joint), pub in states.items():
            angle = 0.3 * math.sin(2 * math.pi * phase) + (0.5 if joint == "knee_flexion" else 0.0)
            pub.put(leg=leg, joint=joint, position_rad=angle, velocity_rad_s=0.3 * 2 * math.pi / 1.1, counter=i % 16)
        for leg, pub in phases.items():
            pub.put(leg=leg, phase=phase if leg == "left" else (phase + 0.5) % 1.0, uncertainty=0.02, valid=True)
        can_rx.put(frames=[RawCanFrame(t_ns=now_ns(), arbitration_id=0x101, data_hex=f"{i % 256:02x}00ff", dlc=3,
                                       name="joint_state")])
        if i % 10 == 0:
            traj.put(leg="left", joint="knee_flexion", knot_phase=grid[:12], knot_angle_rad=[0.1] * 12, phase=grid,
                     position_rad=[0.5 * math.sin(2 * math.pi * p) for p in grid], velocity_rad_s=[0.0] * 21,
                     period_s=1.1, speed_m_s=0.6, cycle=i // 10)
            raw.put(f'{{"note": "untyped", "i": {i}}}'.encode())
            node.count(f"pub:{UNTYPED}")
        if i % 50 == 0:
            bad.put(b'{"stamp_ns": 1, "source": "x", "seq": 0, "mode": "fly"}')  # no such mode
            node.count(f"pub:{keys.PILOT_COMMAND}")
        i += 1
        time.sleep(max(0.0, start + i * period - time.monotonic()))
