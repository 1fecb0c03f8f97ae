"""Is the setpoint stream in a recording continuous? (issues 22, 26)

Two different things, told apart: the trajectory never jumps (each setpoint is within the joint's
velocity limit of the one before, over the time between their stamps, also across holds, releases
and pauses), and the stream never pauses (a stall of the control process: then the bridge's
per-frame step bound, `bridge_can.safety.step_bound_rad`, limits a step that is the stall's doing,
not the trajectory's). A test asserts the first always and reports the second.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

from bridge_can.safety import STEP_WINDOW_S
from shared.config import Config

TOLERANCE_RAD = math.radians(0.05)  # float noise and the hold latch's rounding
# A setpoint is computed for the moment its core step ran and stamped when published: on a loaded
# machine the two differ by milliseconds, which shortens or stretches the stamps' spacing. Allowed:
# the velocity limit over the spacing plus this much (a 27 deg step, issue 22, is 40 ms at 600 deg/s).
JITTER_S = 0.010


def setpoint_streams(messages: Iterable[Any]) -> dict[tuple[str, str], list[dict]]:
    """The trajectory service's setpoints per joint, in stamp order (others' are not its doing)."""
    streams: dict[tuple[str, str], list[dict]] = {}
    for m in messages:
        if m.key.startswith("exo/joint/") and m.key.endswith("/setpoint"):
            try:
                s = json.loads(m.data)
                if s["source"] == "trajectory" and isinstance(s["position_rad"], float):
                    streams.setdefault((s["leg"], s["joint"]), []).append(s)
            except (ValueError, KeyError, TypeError):
                continue  # injected garbage (drills) is not the trajectory's
    for stream in streams.values():
        stream.sort(key=lambda s: s["stamp_ns"])
    return streams


@dataclass(frozen=True)
class Jump:
    leg: str
    joint: str
    step_rad: float
    dt_s: float
    stamp_ns: int  # of the setpoint after the jump
    modes: tuple[str, str]
    sequence: tuple[int, int]  # the two setpoints' seq: a gap or a reset tells a restart apart

    def __str__(self) -> str:
        return (f"{self.leg} {self.joint}: {math.degrees(self.step_rad):.2f} deg in {self.dt_s * 1e3:.1f} ms "
                f"({self.modes[0]} -> {self.modes[1]}, seq {self.sequence[0]} -> {self.sequence[1]}, "
                f"t={self.stamp_ns})")


def jumps(messages: Iterable[Any], cfg: Config) -> list[Jump]:
    """Setpoints further from the previous one than the joint's velocity limit allows (+ JITTER_S)."""
    found = []
    for (leg, joint), stream in setpoint_streams(messages).items():
        vmax = cfg.limits(joint).velocity_max
        for a, b in pairwise(stream):
            dt = (b["stamp_ns"] - a["stamp_ns"]) / 1e9
            step = abs(b["position_rad"] - a["position_rad"])
            if step > vmax * (dt + JITTER_S) + TOLERANCE_RAD:
                found.append(Jump(leg, joint, step, dt, b["stamp_ns"], (a["mode"], b["mode"]), (a["seq"], b["seq"])))
    return found


STREAM_END_S = 0.1  # a longer gap is the stream ending (e-stop, a restart), not a stall


def stalls(messages: Iterable[Any]) -> int:
    """Gaps in a joint's running stream longer than the bridge's step window (and not its end)."""
    count = 0
    for stream in setpoint_streams(messages).values():
        stamps = [s["stamp_ns"] for s in stream]
        count += sum(1 for a, b in pairwise(stamps)
                     if STEP_WINDOW_S * 1e9 < b - a <= STREAM_END_S * 1e9)
    return count
