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
# frame when that is more (a frame 7-10 ms after the previous one at walking speed), counting at most
# this long: after a pause the bound is the per-frame one again, never a licence for a jump.
STEP_WINDOW_S = 0.010


def step_bound_rad(limits: JointLimits, bridge: BridgeConfig, since_last_s: float | None) -> float:
    per_frame = math.radians(bridge.max_step_deg)
    if since_last_s is None:
        return per_frame
    return max(per_frame, limits.velocity_max * min(max(since_last_s, 0.0), STEP_WINDOW_S))


def check_setpoint(
    position_rad: float,
    velocity_rad_s: float,
    stamp_ns: int,
    now_ns: int,
    last_commanded_rad: float | None,
    limits: JointLimits,
    bridge: BridgeConfig,
    since_last_s: float | None = None,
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
        step = step_bound_rad(limits, bridge, since_last_s)
        bounded = clamp(position, last_commanded_rad - step, last_commanded_rad + step)
        if bounded != position:
            position = clamp(bounded, limits.position_min, limits.position_max)
            reasons.append(STEP_LIMITED)
    return Verdict(True, position, velocity, reasons)


def hold_position(measured_rad: float, limits: JointLimits) -> float:
    """Where to hold a joint: where it is, but never outside its limits."""
    return limits.clamp(measured_rad)
