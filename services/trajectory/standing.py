"""`stand` brings the legs to the upright standing pose (issue 33): from what each joint was commanded
(its position and velocity) to `shared.pose` along a quintic with zero acceleration at both ends and
zero velocity at the end. Each joint's duration is the shortest, in steps of `STEP_S`, that keeps it
within its position, velocity and acceleration limits, at least `MIN_PERIODS` of a gait cycle where
that is possible (a leg in swing carries its step on and sets it down instead of stopping in the air;
a knee extending fast towards its limit takes a shorter path that does not overshoot it), at most
`MAX_PERIODS` from walking. From rest (the release of an
e-stop, a pilot held still) the start is gentle as well: no joint moves more than `START_MOVE_RAD` in
the first `START_WINDOW_S` (what the drives were held at is where the release begins).

A freeze in place is the `hold` command's (and the e-stop's), not `stand`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.config import JointLimits

MIN_PERIODS = 0.6
MAX_PERIODS = 1.5
STEP_S = 0.05
MAX_FROM_REST_S = 6.0  # from rest no cycle bounds it; a longest path (a full knee flexion) fits
START_WINDOW_S = 0.2
START_MOVE_RAD = math.radians(0.4)  # under the 0.5° the release's first 200 ms may move
_CHECK = np.linspace(0.0, 1.0, 41)


@dataclass(frozen=True)
class Start:
    position: float
    velocity: float
    target: float
    limits: JointLimits


class ToStand:
    """One joint's path: position and velocity at time t (the gait phase plays no part)."""

    def __init__(self, start: Start, t0_ns: int, duration_s: float) -> None:
        self.target, self.t0_ns, self.duration_s = start.target, t0_ns, duration_s
        self._coef = _quintic(start.position, start.velocity, start.target, duration_s)
        self.sent_ns: int | None = None  # when a point of it last went out

    def resume(self, t_ns: int, step_ns: int) -> None:
        """Nothing of the path went out for longer than a control step (the joint's state was stale,
        or the process stalled; the bridge held the joint): it goes on from the point sent last, not
        from where the clock would have taken it (a step), nor from rest again (under repeated stale
        states, restarts at rest crept 0.3 deg in 20 s on a loaded machine)."""
        if self.sent_ns is not None and t_ns - self.sent_ns > 2 * step_ns:
            self.t0_ns += t_ns - self.sent_ns - step_ns

    def at(self, phase: float, t_ns: int) -> tuple[float, float]:
        s = min(max((t_ns - self.t0_ns) / 1e9, 0.0), self.duration_s)
        pos, vel, _acc = _evaluate(self._coef, s)
        return pos, vel

    def done(self, t_ns: int) -> bool:
        return t_ns - self.t0_ns >= self.duration_s * 1e9

    def settled(self, t_ns: int) -> ToStand:
        return self


def _quintic(p0: float, v0: float, p1: float, T: float) -> tuple[float, ...]:
    """Coefficients of p(s), s in [0, T]: p(0)=p0, p'(0)=v0, p''(0)=0, p(T)=p1, p'(T)=p''(T)=0."""
    h = p1 - p0
    return (p0, v0, 0.0, (20 * h - 12 * v0 * T) / (2 * T**3), (-30 * h + 16 * v0 * T) / (2 * T**4),
            (12 * h - 6 * v0 * T) / (2 * T**5))


def _evaluate(c: tuple[float, ...], s: Any) -> tuple[Any, Any, Any]:
    """Position, velocity and acceleration of the quintic `c` at s (a float or an array), Horner."""
    pos = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
    vel = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
    acc = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
    return pos, vel, acc


def _within_limits(start: Start, T: float, from_rest: bool) -> bool:
    c = _quintic(start.position, start.velocity, start.target, T)
    pos, vel, acc = _evaluate(c, _CHECK * T)
    lim = start.limits
    if np.min(pos) < lim.position_min or np.max(pos) > lim.position_max:
        return False
    if np.max(np.abs(vel)) > lim.velocity_max or np.max(np.abs(acc)) > lim.acceleration_max:
        return False
    if from_rest:
        moved = _evaluate(c, min(START_WINDOW_S, T))[0] - start.position
        return abs(moved) <= START_MOVE_RAD
    return True


def duration_s(start: Start, period_s: float, from_walking: bool) -> float:
    """The joint's duration, a multiple of STEP_S: the shortest within its limits (position, velocity,
    acceleration) from MIN_PERIODS of a cycle on; where none is (a knee extending fast towards its
    limit would overshoot it on a long path), the longest shorter one that is; at most MAX_PERIODS of
    a cycle from walking (the limits then give way: the bridge bounds what remains), MAX_FROM_REST_S
    from rest."""
    low = MIN_PERIODS * period_s
    high = MAX_PERIODS * period_s if from_walking else MAX_FROM_REST_S
    candidates = [STEP_S * k for k in range(1, int(high / STEP_S + 1e-9) + 1)]
    feasible = [T for T in candidates if _within_limits(start, T, not from_walking)]
    preferred = [T for T in feasible if low - 1e-9 <= T]
    if preferred:
        return preferred[0]
    return feasible[-1] if feasible else high
