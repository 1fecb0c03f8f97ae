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

Repairs (`SafetyFilter.filter`), in this order, exact array operations on the key-point angles (at
fixed phases the spline is linear in them: `spline.CurveOps`, no spline rebuild):
  clamp     key points beyond a position limit by up to CLAMP_MAX: set to MARGIN inside it (a local
            change: the curve flattens against the limit there, elsewhere it is unchanged); where the
            spline still overshoots between them, a further MARGIN inside, up to CLAMP_STEPS times
  connect   continuity error up to CONNECT_MAX: a smooth offset over the whole cycle along the model's
            anchor direction (anchor.py: Σ b / bᵀΣb, the same correction the generator applies; a plain
            shift without Σ) puts the curve on the target; re-clamp; twice at most
  compress  remaining position/velocity/acceleration excess: scale the curve about the continuity
            target by s >= COMPRESS_MIN (amplitude and all derivatives shrink by s; continuity kept)
Anything else (non-finite or malformed output, larger errors) is replaced by the population-mean
trajectory for the speed (conditioned on the anchor by the generator), repaired the same way without
bounds, or — if clamping keeps it off the target — shifted onto the target and compressed
(`connect_and_compress`), which cannot fail while the target is inside the limits: no flat hold for a
fitted population mean. Only a malformed fallback holds (a flat curve at the target). Every event is
counted.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from services.trajectory.anchor import direction as anchor_direction
from services.trajectory.keypoints import KeypointError, KeypointSpline
from services.trajectory.spline import CurveOps
from shared.config import JointLimits
from shared.keys import JointName

CONTINUITY_TOL = math.radians(2.0)  # below the bridge's 3° step limit; the service blends the rest
CONNECT_MAX = math.radians(20.0)  # a network output further than this from the current position is replaced
# Like CONNECT_MAX, this bound only chooses whether the network's curve or the population mean is
# repaired (the fallback is repaired without bounds; every result passes the same rules): 12° sent 440
# of 7720 knee updates to the fallback with a knee 10° below the models' convention (hyperextension
# there reaches -26°); 20° keeps them on the network (docs/trajectory.md, "The last cycle's offset").
CLAMP_MAX = math.radians(20.0)
MARGIN = math.radians(1.0)
# Where the spline still overshoots a limit between clamped key points, they move a further MARGIN
# inside, up to this many times, before the whole curve is compressed: a knee 10° below its
# convention, flattened against the -5° limit, kept its swing (compressed about a stance target
# near the limit, it lost a quarter of it: docs/trajectory.md, "The last cycle's offset").
CLAMP_STEPS = 3
COMPRESS_MIN = 0.5  # fast walking needs up to ~2x the configured acceleration bound (docs/trajectory.md)
GRID = np.linspace(0.0, 1.0, 201)[:-1]  # 0.5 % of the cycle (the service clamps between samples too)
_STEP = GRID[1] - GRID[0]


def target(limits: JointLimits, angle: float) -> float:
    """The continuity target: the current angle, kept MARGIN inside the position limits."""
    return limits.clamp(float(angle), MARGIN)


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


def limit_violations(prof: Profile, limits: JointLimits, eps: float = 1e-9) -> list[str]:
    """The joint limits a sampled cycle breaks: the one place these rules are written."""
    found = []
    if prof.position.min() < limits.position_min - eps or prof.position.max() > limits.position_max + eps:
        found.append("position")
    if np.abs(prof.velocity).max() > limits.velocity_max + eps:
        found.append("velocity")
    if np.abs(prof.acceleration).max() > limits.acceleration_max + eps:
        found.append("accel")
    return found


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
    found = limit_violations(profile(spline, period_s), limits)
    if anchor is not None:
        phase, angle = anchor
        if abs(float(spline(phase)) - target(limits, angle)) > CONTINUITY_TOL:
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


def _well_formed(kp: np.ndarray, period_s: float) -> list[str]:
    """The rules checked before any spline exists (same as `violations`); on plain floats (24 numbers:
    cheaper than numpy's per-call overhead on the control path)."""
    if kp.shape != (12, 2):
        return ["finite"]
    phase, angle = kp[:, 0].tolist(), kp[:, 1].tolist()
    if not all(map(math.isfinite, phase + angle)):
        return ["finite"]
    if not (period_s > 0 and math.isfinite(period_s)):
        return ["period"]
    span = max(max(angle) - min(angle), 1e-12)
    if (abs(phase[0]) > 1e-9 or abs(phase[-1] - 1.0) > 1e-9 or any(b <= a for a, b in pairwise(phase))
            or abs(angle[0] - angle[-1]) > 1e-6 * span):
        return ["structure"]
    return []


class _Cycle:
    """One candidate's angles on its fixed phases, checked and repaired with `spline.CurveOps` (array
    operations: no spline rebuild). Mirrors `violations` exactly (same grid, same difference scheme)."""

    def __init__(self, kp: np.ndarray, period_s: float, limits: JointLimits, anchor: tuple[float, float],
                 cov: np.ndarray | None) -> None:
        self.x = kp[:, 0].copy()
        y = kp[:, 1].copy()
        y[-1] = y[0]
        self.y = y
        self.ops = CurveOps(self.x, GRID)
        self.period_s, self.limits, self.cov = period_s, limits, cov
        phase, angle = float(anchor[0]), float(anchor[1])
        self.phase = phase % 1.0 if math.isfinite(phase) else 0.0
        self.target = target(limits, angle if math.isfinite(angle) else 0.0)
        self._at_phase = self.ops.point(self.phase)

    @property
    def y(self) -> np.ndarray:
        return self._y

    @y.setter
    def y(self, value: np.ndarray) -> None:
        value.flags.writeable = False  # every repair assigns a new array, so the kept slopes follow it
        self._y, self._m = value, None

    def _slopes(self) -> np.ndarray:
        if self._m is None:
            self._m = self.ops.slopes(self._y)
        return self._m

    def keypoints(self) -> np.ndarray:
        return np.column_stack([self.x, self.y])

    def profile(self) -> Profile:
        pos, dpos = self.ops.profile(self.y, self._slopes())
        ddpos = np.empty_like(dpos)  # periodic central difference, as `profile`
        ddpos[1:-1] = dpos[2:] - dpos[:-2]
        ddpos[0], ddpos[-1] = dpos[1] - dpos[-1], dpos[0] - dpos[-2]
        ddpos /= 2 * _STEP
        return Profile(pos, dpos / self.period_s, ddpos / self.period_s**2)

    def continuity_error(self) -> float:
        i, a0, a1, b0, b1 = self._at_phase
        y, m = self._y, self._slopes()
        return self.target - float(a0 * y[i] + a1 * y[i + 1] + b0 * m[i] + b1 * m[i + 1])

    def violations(self) -> list[str]:
        found = limit_violations(self.profile(), self.limits)
        if abs(self.continuity_error()) > CONTINUITY_TOL:
            found.append("continuity")
        return found

    def clamp(self, margin: float = MARGIN) -> None:
        self.y = np.clip(self.y, self.limits.position_min + margin, self.limits.position_max - margin)

    def position_excess(self) -> bool:
        """The curve beyond a position limit between its (clamped) key points: the spline overshoots."""
        pos, _ = self.ops.profile(self.y, self._slopes())
        return bool(pos.min() < self.limits.position_min or pos.max() > self.limits.position_max)

    def connect(self) -> float:
        """Move the curve at the current phase onto the target along the anchor direction (a smooth
        offset over the whole cycle: Σ-weighted, or a plain shift); returns the error it removed."""
        delta = self.continuity_error()
        y = self.y + delta * anchor_direction(self.ops.row(self.phase, self.y), self.cov)
        y[-1] = y[0]
        self.y = y
        return delta

    def compress(self, compress_min: float) -> bool:
        """Scale about the target so position, velocity and acceleration fit (continuity kept)."""
        s = _compress_factor(self.profile(), self.target, self.limits)
        if s < 1.0:
            if s < compress_min:
                return False
            self.y = self.target + s * (self.y - self.target)
        return True


class SafetyFilter:
    """Repairs or replaces unsafe key points; `counters` tallies every event."""

    def __init__(self, limits: dict[str, JointLimits]) -> None:
        self.limits = limits
        self.counters: Counter[str] = Counter()

    def filter(self, joint: JointName, keypoints: np.ndarray, period_s: float, anchor: tuple[float, float],
               fallback_keypoints: np.ndarray | Callable[[], np.ndarray],
               cov: np.ndarray | None = None) -> FilterResult:
        """Safe key points for `joint`. `fallback_keypoints`: the population mean for the speed (or a
        function returning it, called only when needed). `cov`: the model's key-point residual
        covariance (anchor.py): continuity repairs follow it."""
        limits = self.limits[joint]
        self.counters["checked"] += 1
        kp = np.asarray(keypoints, dtype=float)
        raw = _well_formed(kp, period_s)
        if not raw:
            cycle = _Cycle(kp, period_s, limits, anchor, cov)
            raw = cycle.violations()
            if not raw:
                return FilterResult(kp)
        for v in raw:
            self.counters[f"violation:{v}"] += 1
        if not ({"finite", "structure", "period"} & set(raw)):
            fixed = _repair(cycle, CONNECT_MAX, CLAMP_MAX, COMPRESS_MIN)
            if fixed is not None:
                self.counters["repaired"] += 1
                return FilterResult(fixed, repaired=True, reasons=raw)
        self.counters["fallback"] += 1
        safe_period = period_s if period_s > 0 and math.isfinite(period_s) else 1.0
        fb = fallback_keypoints() if callable(fallback_keypoints) else fallback_keypoints
        fixed = self._fallback(joint, fb, safe_period, anchor, cov)
        return FilterResult(fixed, fallback=True, reasons=[*raw, "fallback"])

    def _fallback(self, joint: JointName, fallback_keypoints: np.ndarray, period_s: float,
                  anchor: tuple[float, float], cov: np.ndarray | None) -> np.ndarray:
        """The population mean made safe. First the gentle repair (clamp, connect, compress); if that
        cannot meet continuity, connect then compress only, which cannot fail (see `connect_and_compress`)."""
        limits = self.limits[joint]
        fb = np.asarray(fallback_keypoints, dtype=float)
        if not _well_formed(fb, period_s):
            fixed = _repair(_Cycle(fb, period_s, limits, anchor, cov), math.inf, math.inf, 0.0)
            if fixed is None:
                self.counters["fallback_compressed"] += 1
                fixed = connect_and_compress(_Cycle(fb, period_s, limits, anchor, None))
            if fixed is not None:
                return fixed
        self.counters["hold"] += 1  # only a malformed fallback (not a fitted population mean) gets here
        fixed = np.column_stack([np.linspace(0.0, 1.0, 12), np.full(12, target(limits, anchor[1])
                                                                     if np.isfinite(anchor[1]) else 0.0)])
        if not np.isfinite(fixed).all():
            fixed[:, 1] = target(limits, 0.0)
        return fixed


def _repair(cycle: _Cycle, connect_max: float, clamp_max: float, compress_min: float) -> np.ndarray | None:
    """clamp -> connect (twice: a connect can push a clamped key point out again) -> compress; None
    when a step would exceed its bound or the result is still unsafe."""
    excess = max(float(cycle.y.max()) - cycle.limits.position_max, cycle.limits.position_min - float(cycle.y.min()),
                 0.0)
    if excess > clamp_max:
        return None
    cycle.clamp()
    for _ in range(2):
        if abs(cycle.continuity_error()) <= CONTINUITY_TOL:
            break
        if abs(cycle.connect()) > connect_max:
            return None
        cycle.clamp()
    for step in range(2, 2 + CLAMP_STEPS):
        if not cycle.position_excess():
            break
        cycle.clamp(step * MARGIN)
        if abs(cycle.continuity_error()) > CONTINUITY_TOL:
            if abs(cycle.connect()) > connect_max:
                return None
            cycle.clamp(step * MARGIN)
    if not cycle.compress(compress_min):
        return None
    return cycle.keypoints() if not cycle.violations() else None


def connect_and_compress(cycle: _Cycle) -> np.ndarray | None:
    """The repair that always succeeds on a well-formed cycle whose target lies inside the limits:
    a plain shift puts the curve exactly on the target at the current phase (the basis rows sum to 1
    and a shift keeps every step sign, so the spline shifts exactly); scaling about the target by
    s in (0, 1] keeps that point, keeps the extremum pattern (so the spline scales exactly), and with
    s = the `_compress_factor` brings position, velocity and acceleration inside their limits, since
    the target is MARGIN inside the position limits (s > 0). Returns None only on round-off surprises."""
    cycle.connect()
    cycle.compress(0.0)
    return cycle.keypoints() if not cycle.violations() else None
