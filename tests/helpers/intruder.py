"""A process with a valid certificate of the wrong role that tries to move the legs.

    python intruder.py ROLE N --set KEY=VALUE ...

Authenticated as ROLE, it puts `estop` on exo/pilot/command and a setpoint on every joint N times
each, then prints how many it sent. The router must drop every one (shared/security.py)."""

import sys
import time

from exo.cli import parse_set
from shared import keys
from shared.config import load_config
from shared.node import Node

role, n = sys.argv[1], int(sys.argv[2])
overrides = parse_set([a for a in sys.argv[3:] if a != "--set"])
cfg = load_config(overrides={**overrides, "security.role": role}, environ={})
with Node("intruder", cfg) as node:
    command = node.publisher(keys.PILOT_COMMAND)
    setpoints = {lj: node.publisher(keys.joint_setpoint(*lj)) for lj in keys.ALL_JOINTS}
    time.sleep(0.3)
    sent = 0
    for _ in range(n):
        command.put(mode="estop", speed_m_s=0.0)
        for (leg, joint), pub in setpoints.items():
            pub.put(leg=leg, joint=joint, position_rad=1.2, velocity_rad_s=0.0, mode="track")
        sent += 1
        time.sleep(0.005)
    time.sleep(0.3)
    print(f"sent {sent}", flush=True)
