"""The safety filter: nothing unsafe leaves the trajectory generator.

Rules (`violations`), checked on a dense phase grid of the spline through the key points, with the
period turning phase derivatives into time derivatives:
  finite      every key point is a finite number
  structure   phases rise strictly from 0 to 1, first angle == last angle (the cycle closes)
  position    position_min <= angle <= position_max (cfg.joints, both legs)
  velocity    |d angle / dt| <= velocity_max
  accel       |d² angle / dt²| <= acceleration_max
  continuity  the curve passes within CONTINUITY_TOL of the current position at the current phase
              (the position clipped to MARGIN inside the limits: a joint measured at or beyond a limit
              is led back in)

Repairs (`SafetyFilter.filter`), in this order, each small and exact on the key points (the spline is
linear in the key-point angles at fixed phases):
  clamp     key points beyond a position limit by up to CLAMP_MAX: set to MARGIN inside it (a local
            change: the curve flattens against the limit there, elsewhere it is unchanged)
  shift     continuity error up to SHIFT_MAX: add it to every angle (the shape is kept)
  bend      continuity error beyond that, up to SHIFT_MAX + BEND_MAX: the rest moves only the two key
            points around the current phase (on steep parts a small timing error is a large angle
            error; shifting the whole cycle by it would distort everything else)
  compress  remaining position/velocity/acceleration excess: scale the curve about the continuity
            target by s >= COMPRESS_MIN (amplitude and all derivatives shrink by s; continuity kept)
Anything else (non-finite or malformed output, larger errors) is replaced by the population-mean
trajectory for the speed, shifted to the current position and compressed as far as needed; should
even that fail (it cannot while the current position is within the limits) the joint holds: a flat
curve at the current position. Every event is counted.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from services.trajectory.keypoints import KeypointError, KeypointSpline
from shared.config import Config
from shared.keys import JointName

CONTINUITY_TOL = math.radians(2.0)  # below the bridge's 3° step limit; the service blends the rest
SHIFT_MAX = math.radians(5.0)
BEND_MAX = math.radians(20.0)
CLAMP_MAX = math.radians(12.0)
MARGIN = math.radians(1.0)
COMPRESS_MIN = 0.5  # fast walking needs up to ~2x the configured acceleration bound (docs/trajectory.md)
GRID = np.linspace(0.0, 1.0, 201)[:-1]  # 0.5 % of the cycle (the service clamps between samples too)
_STEP = GRID[1] - GRID[0]


@dataclass(frozen=True)
class JointLimits:
    """A joint's limits in rad, rad/s, rad/s²."""

    position_min: float
    position_max: float
    velocity_max: float
    acceleration_max: float

    @classmethod
    def from_config(cls, cfg: Config, joint: JointName) -> JointLimits:
        lim = cfg.limits(joint)
        return cls(lim.position_min_rad, lim.position_max_rad, lim.velocity_max_rad_s, lim.acceleration_max_rad_s2)

    def target(self, angle: float) -> float:
        """The continuity target: the current angle, kept MARGIN inside the position limits."""
        return float(np.clip(angle, self.position_min + MARGIN, self.position_max - MARGIN))


@dataclass
class Profile:
    """A curve and its time derivatives on GRID."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


def profile(spline: KeypointSpline, period_s: float) -> Profile:
    pos = spline(GRID)
    dpos = spline.derivative(GRID)
    # second derivative: central difference of the analytic first derivative, periodic
    ddpos = (np.roll(dpos, -1) - np.roll(dpos, 1)) / (2 * _STEP)
    return Profile(pos, dpos / period_s, ddpos / period_s**2)


def violations(keypoints: np.ndarray, period_s: float, limits: JointLimits,
               anchor: tuple[float, float] | None = None) -> list[str]:
    """The rules `keypoints` break (empty list: safe). `anchor` = (current phase, current angle)."""
    kp = np.asarray(keypoints, dtype=float)
    if kp.shape != (12, 2) or not np.isfinite(kp).all():
        return ["finite"]
    if not (period_s > 0 and math.isfinite(period_s)):
        return ["period"]
    try:
        spline = KeypointSpline(kp)
    except KeypointError:
        return ["structure"]
    prof = profile(spline, period_s)
    eps = 1e-9
    found = []
    if prof.position.min() < limits.position_min - eps or prof.position.max() > limits.position_max + eps:
        found.append("position")
    if np.abs(prof.velocity).max() > limits.velocity_max + eps:
        found.append("velocity")
    if np.abs(prof.acceleration).max() > limits.acceleration_max + eps:
        found.append("accel")
    if anchor is not None:
        phase, angle = anchor
        if abs(float(spline(phase)) - limits.target(angle)) > CONTINUITY_TOL:
            found.append("continuity")
    return found


def is_safe(keypoints: np.ndarray, period_s: float, limits: JointLimits,
            anchor: tuple[float, float] | None = None) -> bool:
    return not violations(keypoints, period_s, limits, anchor)


def _compress_factor(prof: Profile, target: float, limits: JointLimits) -> float:
    """Largest s <= 1 with target + s (curve - target) within every limit."""
    s = 1.0
    hi, lo = float(prof.position.max()), float(prof.position.min())
    if hi > limits.position_max:
        s = min(s, (limits.position_max - target) / (hi - target))
    if lo < limits.position_min:
        s = min(s, (target - limits.position_min) / (target - lo))
    vmax = float(np.abs(prof.velocity).max())
    if vmax > limits.velocity_max:
        s = min(s, limits.velocity_max / vmax)
    amax = float(np.abs(prof.acceleration).max())
    if amax > limits.acceleration_max:
        s = min(s, limits.acceleration_max / amax)
    return s if s >= 1.0 else max(0.0, s * (1 - 1e-6))


def _compress(kp: np.ndarray, target: float, s: float) -> np.ndarray:
    out = kp.copy()
    out[:, 1] = target + s * (kp[:, 1] - target)
    return out


@dataclass
class FilterResult:
    keypoints: np.ndarray
    repaired: bool = False
    fallback: bool = False
    reasons: list[str] = field(default_factory=list)  # what the raw output violated / what was done


class SafetyFilter:
    """Repairs or replaces unsafe key points; `counters` tallies every event."""

    def __init__(self, limits: dict[str, JointLimits]) -> None:
        self.limits = limits
        self.counters: Counter[str] = Counter()

    def filter(self, joint: JointName, keypoints: np.ndarray, period_s: float, anchor: tuple[float, float],
               fallback_keypoints: np.ndarray) -> FilterResult:
        """Safe key points for `joint`. `fallback_keypoints`: the population mean for the speed."""
        limits = self.limits[joint]
        self.counters["checked"] += 1
        raw = violations(keypoints, period_s, limits, anchor)
        if not raw:
            return FilterResult(np.asarray(keypoints, dtype=float))
        for v in raw:
            self.counters[f"violation:{v}"] += 1
        if not ({"finite", "structure", "period"} & set(raw)):
            fixed = self._repair(keypoints, period_s, limits, anchor, SHIFT_MAX, BEND_MAX, CLAMP_MAX, COMPRESS_MIN)
            if fixed is not None:
                self.counters["repaired"] += 1
                return FilterResult(fixed, repaired=True, reasons=raw)
        self.counters["fallback"] += 1
        safe_period = period_s if period_s > 0 and math.isfinite(period_s) else 1.0
        fixed = self._repair(fallback_keypoints, safe_period, limits, anchor, SHIFT_MAX, math.inf, math.inf, 0.0)
        if fixed is None:  # only reachable with a degenerate fallback: hold the current position
            self.counters["hold"] += 1
            fixed = np.asarray(fallback_keypoints, dtype=float).copy()
            fixed[:, 1] = limits.target(anchor[1])
        return FilterResult(fixed, fallback=True, reasons=[*raw, "fallback"])

    @staticmethod
    def _repair(keypoints: np.ndarray, period_s: float, limits: JointLimits, anchor: tuple[float, float],
                shift_max: float, bend_max: float, clamp_max: float, compress_min: float) -> np.ndarray | None:
        kp = np.asarray(keypoints, dtype=float).copy()
        try:
            KeypointSpline(kp)
        except KeypointError:
            return None
        phase, angle = anchor
        target = limits.target(angle)
        lo, hi = limits.position_min + MARGIN, limits.position_max - MARGIN
        excess = max(float(kp[:, 1].max()) - limits.position_max, limits.position_min - float(kp[:, 1].min()), 0.0)
        if excess > clamp_max:
            return None
        kp[:, 1] = np.clip(kp[:, 1], lo, hi)
        delta = target - float(KeypointSpline(kp)(phase))
        if abs(delta) > CONTINUITY_TOL:
            shift = float(np.clip(delta, -shift_max, shift_max))
            if abs(delta - shift) > bend_max:
                return None
            kp[:, 1] += shift
            if delta != shift:
                kp = _bend(kp, phase, delta - shift)
            kp[:, 1] = np.clip(kp[:, 1], lo, hi)  # what the shift pushed past a limit (at most shift_max)
        prof = profile(KeypointSpline(kp), period_s)
        s = _compress_factor(prof, target, limits)
        if s < 1.0:
            if s < compress_min:
                return None
            kp = _compress(kp, target, s)
        return kp if is_safe(kp, period_s, limits, anchor) else None


def _bend(kp: np.ndarray, phase: float, delta: float) -> np.ndarray:
    """Move the two key points around `phase` (least squares) so the curve there moves by `delta`:
    the spline is linear in the key-point angles, so one probe per key point gives the exact weights."""
    i = int(np.clip(np.searchsorted(kp[:, 0], phase, side="right") - 1, 0, len(kp) - 2))
    knots = [i, i + 1]
    base = float(KeypointSpline(kp)(phase))
    weights = []
    for k in knots:
        probe = kp.copy()
        tied = [0, len(kp) - 1] if k in (0, len(kp) - 1) else [k]  # first and last are one key point
        probe[tied, 1] += 1.0
        weights.append((float(KeypointSpline(probe)(phase)) - base, tied))
    norm = sum(w * w for w, _ in weights)
    out = kp.copy()
    for w, tied in weights:
        out[tied, 1] += delta * w / norm
    return out
