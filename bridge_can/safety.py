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


def check_setpoint(
    position_rad: float,
    velocity_rad_s: float,
    stamp_ns: int,
    now_ns: int,
    last_commanded_rad: float | None,
    limits: JointLimits,
    bridge: BridgeConfig,
) -> Verdict:
    if not (math.isfinite(position_rad) and math.isfinite(velocity_rad_s)):
        return Verdict(False, math.nan, math.nan, [NONFINITE])
    max_age_ns = bridge.setpoint_max_age_ms * 1e6
    # A stamp from the future is as untrustworthy as an old one (same host clock: CLOCK_MONOTONIC).
    if abs(now_ns - stamp_ns) > max_age_ns:
        return Verdict(False, position_rad, velocity_rad_s, [STALE])
    reasons: list[str] = []
    position = clamp(position_rad, limits.position_min_rad, limits.position_max_rad)
    velocity = clamp(velocity_rad_s, -limits.velocity_max_rad_s, limits.velocity_max_rad_s)
    if position != position_rad or velocity != velocity_rad_s:
        reasons.append(CLAMPED)
    if last_commanded_rad is not None:
        step = math.radians(bridge.max_step_deg)
        bounded = clamp(position, last_commanded_rad - step, last_commanded_rad + step)
        if bounded != position:
            position = clamp(bounded, limits.position_min_rad, limits.position_max_rad)
            reasons.append(STEP_LIMITED)
    return Verdict(True, position, velocity, reasons)


def hold_position(measured_rad: float, limits: JointLimits) -> float:
    """Where to hold a joint: where it is, but never outside its limits."""
    return clamp(measured_rad, limits.position_min_rad, limits.position_max_rad)
