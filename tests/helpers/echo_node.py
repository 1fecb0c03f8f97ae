"""A real exo process for tests: answers every WalkCommand with a GaitPeriod carrying its speed."""

import sys

from shared import keys
from shared.config import load_config
from shared.node import Node

endpoint = sys.argv[1]
cfg = load_config(overrides={"zenoh.connect": [endpoint], "rates.health_hz": 20.0}, environ={})
with Node("echo", cfg) as node:
    out = node.publisher(keys.GAIT_PERIOD)

    def on_command(cmd, _key):
        out.put(period_s=1.0, std_s=0.0, prior_s=1.0, prior_std_s=0.0, speed_m_s=cmd.speed_m_s)

    node.subscribe(keys.PILOT_COMMAND, on_command)
    node.install_signal_handlers()
    node.run_until_stopped(float(sys.argv[2]) if len(sys.argv) > 2 else None)
