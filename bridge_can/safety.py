"""Setpoint checks, in one readable function: what the bridge lets through to a joint.

Order: finite → fresh → inside position/velocity limits (clamped) → step from the last commanded
position bounded. Only a verdict with `send=True` is encoded, and the encoder checks limits again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from shared.config import BridgeConfig, JointLimits

NONFINITE = "nonfinite"
STALE = "stale"
CLAMPED = "clamped"
STEP_LIMITED = "step_limited"


@dataclass(slots=True)
class Verdict:
    send: bool
    position_rad: float
    velocity_rad_s: float
    reasons: list[str] = field(default_factory=list)


def clamp(value: float, low: float, high: float) -> float:
    return min(max(value, low), high)


# A frame may move a joint by max_step_deg, or as far as its velocity limit allows since the last
# frame when that is more (a late frame at walking speed), counting at most two setpoint periods (one
# late or lost frame), never less than MIN_STEP_WINDOW_S: after a longer pause the bound is the
# per-frame one again, never a licence for a jump. At 100 Hz a knee extending at 6.8 rad/s moves 3.9 deg
# a frame; a 10 ms window would refuse every frame that came a little late.
MIN_STEP_WINDOW_S = 0.010


def step_window_s(setpoint_hz: float) -> float:
    """How long a joint's velocity limit licenses a step, for setpoints arriving at `setpoint_hz`."""
    return max(MIN_STEP_WINDOW_S, 2.0 / setpoint_hz) if setpoint_hz > 0 else MIN_STEP_WINDOW_S


def step_bound_rad(limits: JointLimits, bridge: BridgeConfig, since_last_s: float | None,
                   window_s: float = MIN_STEP_WINDOW_S) -> float:
    per_frame = math.radians(bridge.max_step_deg)
    if since_last_s is None:
        return per_frame
    return max(per_frame, limits.velocity_max * min(max(since_last_s, 0.0), window_s))


def check_setpoint(
    position_rad: float,
    velocity_rad_s: float,
    stamp_ns: int,
    now_ns: int,
    last_commanded_rad: float | None,
    limits: JointLimits,
    bridge: BridgeConfig,
    since_last_s: float | None = None,
    window_s: float = MIN_STEP_WINDOW_S,
) -> Verdict:
    if not (math.isfinite(position_rad) and math.isfinite(velocity_rad_s)):
        return Verdict(False, math.nan, math.nan, [NONFINITE])
    max_age_ns = bridge.setpoint_max_age_ms * 1e6
    # A stamp from the future is as untrustworthy as an old one (same host clock: CLOCK_MONOTONIC).
    if abs(now_ns - stamp_ns) > max_age_ns:
        return Verdict(False, position_rad, velocity_rad_s, [STALE])
    reasons: list[str] = []
    position = clamp(position_rad, limits.position_min, limits.position_max)
    velocity = clamp(velocity_rad_s, -limits.velocity_max, limits.velocity_max)
    if position != position_rad or velocity != velocity_rad_s:
        reasons.append(CLAMPED)
    if last_commanded_rad is not None:
        step = step_bound_rad(limits, bridge, since_last_s, window_s)
        bounded = clamp(position, last_commanded_rad - step, last_commanded_rad + step)
        if bounded != position:
            position = clamp(bounded, limits.position_min, limits.position_max)
            reasons.append(STEP_LIMITED)
    return Verdict(True, position, velocity, reasons)


def hold_position(measured_rad: float, limits: JointLimits) -> float:
    """Where to hold a joint: where it is, but never outside its limits."""
    return limits.clamp(measured_rad)
