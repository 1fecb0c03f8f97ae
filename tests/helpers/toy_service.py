"""A toy ServiceCore run by the real runtime: a period of 1 s per m/s commanded, republished at 50 Hz.
A command of SLOW_SPEED takes the core 150 ms to handle (a stall between computing and publishing)."""

import sys
import time

from shared import keys
from shared.config import load_config
from shared.service import run_service

SLOW_SPEED = 2.5
SLOW_S = 0.15


class ToyCore:
    name = "toy"
    inputs = (keys.PILOT_COMMAND,)
    tick_hz = 50.0

    def __init__(self, cfg=None, model_dir=None) -> None:  # the ServiceCore constructor; no model to load
        self.speed = None
        self.ticks = 0

    def _period(self) -> list:
        if self.speed is None:
            return []
        return [(keys.GAIT_PERIOD, {"period_s": 1.0 + self.speed, "std_s": 0.0, "prior_s": 1.0,
                                    "prior_std_s": 0.0, "speed_m_s": self.speed})]

    def handle(self, key, msg, t_ns):
        self.speed = msg.speed_m_s
        out = self._period()
        if self.speed == SLOW_SPEED:
            time.sleep(SLOW_S)
        return out

    def tick(self, t_ns):
        self.ticks += 1
        return self._period()

    def health(self):
        return {"counters": {"ticks": self.ticks}}


if __name__ == "__main__":
    cfg = load_config(overrides={"zenoh.connect": [sys.argv[1]], "rates.health_hz": 10.0}, environ={})
    raise SystemExit(run_service(ToyCore(), cfg, float(sys.argv[2])))
