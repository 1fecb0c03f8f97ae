"""Streaming gait-phase estimator of one leg: the code the service runs and evaluation scores.

Per sample (joint angles and velocities of the leg, in time order):
1. checks: a joint whose sample is older than `stale_after_ms` is dropped (the next smaller joint
   set is used, e.g. knee only); a non-finite or implausible value (outside the joint limits by more
   than `range_margin_deg`, or faster than twice `velocity_max`) makes the sample invalid;
2. measurement: the sub-model for the available joints maps (angle, velocity × period) to a phase
   on the circle, with a confidence (length of its (cos, sin) output);
3. post-filter: a second-order phase-locked loop on the unwrapped phase: the phase advances at the
   estimated cadence and is pulled towards the measurement by the wrapped innovation, weighted by
   the confidence; the cadence integrates the innovation (so it follows the pilot even when the
   period prior is off). The published phase never moves backwards; it jumps forward only at a
   detected reset: the measurement wrapping into a new cycle ahead of the filter, or re-acquisition
   after an invalid spell. Each crossing of 100 % is a heel strike; the time between two
   consecutive crossings of an uninterrupted track is a completed cycle (`cycle`, `last_cycle_s`);
   so is the span before a track's first crossing when the leg moved throughout it for a period
   (`FULL_WINDOW`; the warm-up of a walk from rest: `cycle` counts it, `last_cycle_s` is None);
4. standing: every joint slower than `min_motion_deg_s` for 0.2 periods (0.2–0.5 s; a joint's
   velocity crosses zero at the turning points of walking, but only for an instant) → invalid,
   phase held, track restarted on the next movement.
Velocities are normalised by the estimator's own period (1 / cadence), seeded by the period
service (`set_period`) or `default_period_s` before one arrives.
Centred sub-models (`PhaseNet.centre`) see each joint's angle minus its running mean over the last
period (`RunningMean`) plus the population's mean at that period: a constant offset of the joint
(another zero, another marker model) is removed after one period of walking. The first acquisition
waits for that period (`starting`); after a stop, until the window is full again, the offset last
measured is used.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from services.phase.net import PhaseModelSet, PhaseNet
from shared.config import Config

TWO_PI = 2.0 * math.pi
VELOCITY_LIMIT_FACTOR = 2.0  # a measured speed above 2× the joint's velocity_max is a sensor fault
WARMUP_TAUS = 2.0  # acquire only after the history EMAs ran this many of their (longest) time constants


@dataclass(frozen=True)
class FilterParams:
    """Post-filter tuning (chosen by the streaming evaluation, see docs/phase.md)."""

    natural_per_cycle: float = 0.3  # PLL bandwidth in units of the cadence: lower = smoother, slower to follow
    damping: float = 1.0
    outlier_scale: float = 0.1  # innovation (cycles) at which a measurement's weight is halved
    uncertainty_tau_s: float = 1.0
    still_periods: float = 0.2  # every joint slower than min_motion_deg_s this long (in periods) = standing
    still_min_s: float = 0.2
    still_max_s: float = 0.5
    min_period_s: float = 0.7
    max_period_s: float = 5.0


@dataclass(frozen=True)
class PhaseEstimate:
    phase: float
    uncertainty: float
    valid: bool
    cycle: int
    last_cycle_s: float | None
    reason: str  # "ok", "standing", "stale", "invalid_input", "starting"
    inputs: tuple[str, ...]


JointSample = tuple[float, float, int]  # (position_rad, velocity_rad_s, stamp_ns)
FULL_WINDOW = 0.95  # a running mean over at least this share of a period is a cycle mean


class RunningMean:
    """Time-weighted mean of one joint's angle over the last `window_s`: O(1) per sample (amortised)."""

    def __init__(self) -> None:
        self._q: deque[tuple[float, float]] = deque()
        self._sum = self._span = 0.0

    def add(self, value: float, dt: float, window_s: float) -> None:
        if dt > 0:
            self._q.append((value * dt, dt))
            self._sum += value * dt
            self._span += dt
        while self._q and self._span - self._q[0][1] >= window_s:
            v, d = self._q.popleft()
            self._sum -= v
            self._span -= d
        if not self._q:
            self._sum = self._span = 0.0

    def mean(self, window_s: float) -> float | None:
        """The mean over a full window, else None."""
        return self._sum / self._span if self._span >= FULL_WINDOW * window_s else None


def ema_step(h: float) -> tuple[float, float, float]:
    """One step of an exponential moving average (time constant tau) over a step of h = dt / tau, exact
    for an input that moves linearly between its samples: y = decay·y + gain·x − slope·(x − x_prev).
    The networks were trained on the continuous EMA of the cycle (`playback.ema_of_cycle`); the usual
    update `y += (1 − e^−h)(x − y)` holds each sample over the step before it, which leads that by
    half a sample (0.45 % of a 1.1 s cycle at 100 Hz) and made the estimate lead (issue 37)."""
    if h <= 0.0:
        return 1.0, 0.0, 0.0
    decay = math.exp(-h)
    gain = 1.0 - decay
    return decay, gain, gain / h - decay


class StreamingPhaseEstimator:
    def __init__(self, models: PhaseModelSet, cfg: Config, params: FilterParams | None = None) -> None:
        self.models = models
        self.params = params or FilterParams(min_period_s=cfg.period.min_s, max_period_s=cfg.period.max_s)
        self.stale_ns = int(cfg.phase.stale_after_ms * 1e6)
        self.min_motion = cfg.phase.min_motion_deg_s
        margin = cfg.phase.range_margin_deg
        # The estimator works in degrees (its features are): the limits in them, widened by the margin.
        self.limits = {j: (math.degrees(lim.position_min) - margin, math.degrees(lim.position_max) + margin,
                           VELOCITY_LIMIT_FACTOR * math.degrees(lim.velocity_max))
                       for j, lim in ((j, cfg.limits(j)) for j in cfg.joints)}
        self.prior_period_s = cfg.phase.default_period_s
        self._offset: dict[tuple[tuple[str, ...], str], float] = {}  # last cycle mean - population level
        self.cycle = 0
        self.last_cycle_s: float | None = None
        self._unlock()
        self._phase = 0.0  # unwrapped
        self._last: PhaseEstimate = PhaseEstimate(0.0, 0.5, False, 0, None, "starting", ())

    # -- inputs from other services -------------------------------------------------------------
    def set_period(self, period_s: float) -> None:
        """The period service's estimate: seeds the cadence at (re-)acquisition and bounds nothing else."""
        if math.isfinite(period_s) and period_s > 0:
            self.prior_period_s = min(max(period_s, self.params.min_period_s), self.params.max_period_s)

    @property
    def period_s(self) -> float:
        return 1.0 / self._rate if self._locked else self.prior_period_s

    # -- the stream ----------------------------------------------------------------------------
    def update(self, t_ns: int, samples: Mapping[str, JointSample]) -> PhaseEstimate:
        """One step with the leg's latest sample per joint (SI units, stamps on `t_ns`'s clock)."""
        fresh: dict[str, tuple[float, float]] = {}
        for joint, (pos, vel, stamp) in samples.items():
            if t_ns - stamp > self.stale_ns:
                continue
            pos_deg, vel_deg = math.degrees(pos), math.degrees(vel)
            lo, hi, vmax = self.limits[joint]
            if not (lo <= pos_deg <= hi and abs(vel_deg) <= vmax):  # also catches NaN
                return self._invalid(t_ns, "invalid_input")
            fresh[joint] = (pos_deg, vel_deg)
        nets = self.models.covering(fresh.keys())
        if not nets:
            return self._invalid(t_ns, "stale")
        return self._step(t_ns, nets, fresh)

    def _step(self, t_ns: int, nets: list[PhaseNet], fresh: dict[str, tuple[float, float]]) -> PhaseEstimate:
        net = nets[0]
        p = self.params
        dt = (t_ns - self._t_ns) / 1e9 if self._t_ns is not None else 0.0
        if dt < 0 or dt * 1e9 > self.stale_ns:
            self._unlock()
            dt = 0.0
        self._t_ns = t_ns
        period = self.period_s
        joints = net.joints
        moving = max(abs(fresh[j][1]) for j in joints) >= self.min_motion
        if moving and self._moving_since_s is None:
            self._moving_since_s = t_ns / 1e9
        if not moving and self._still_s == 0.0:  # stillness begins: remember where, in case it is a stop
            self._before_still = (self._phase, self.cycle, self.last_cycle_s)
        self._still_s = 0.0 if moving else self._still_s + dt
        hold_s = min(max(p.still_periods * period, p.still_min_s), p.still_max_s)
        if self._still_s >= hold_s:
            if self._locked and self._before_still is not None:
                # A stop: undo what the filter extrapolated while the leg was already still (the
                # held phase is where it stopped; a heel strike "seen" meanwhile was not one).
                self._phase, self.cycle, self.last_cycle_s = self._before_still
            self._locked = False
            self._last_wrap_s = self._moving_since_s = None
            self._warm_s = 0.0
            self._means = {}  # standing is no cycle: the next walk measures its own mean
            return self._publish(False, "standing", joints)

        self._update_history(fresh, dt, period, net.ema_taus)
        if not self._locked:
            self._warm_s += dt
            if self._warm_s < WARMUP_TAUS * max(net.ema_taus, default=0.0) * period or not self._centred(nets, period):
                return self._publish(False, "starting", joints)  # history features not settled yet
        c = s = 0.0
        for sub in nets:  # e.g. hip+knee and knee only: the knee-only net saw 27× more cycles
            dc, ds = sub.vector(self._features(sub, fresh, period))
            c, s = c + dc, s + ds
        measured = (math.atan2(s, c) / TWO_PI) % 1.0
        confidence = min(1.0, math.hypot(c, s) / len(nets))
        t_s = t_ns / 1e9

        if not self._locked:  # (re-)acquisition: take the measurement, cadence from the prior
            self._phase = math.floor(self._phase) + 1.0 + measured if self._started else measured
            self._rate = 1.0 / self.prior_period_s
            self._locked, self._started = True, True
            self._innov2 = 0.05**2
            self._measured_prev = measured
            return self._publish(True, "ok", joints)

        wn = TWO_PI * p.natural_per_cycle * self._rate
        k1, k2 = 2.0 * p.damping * wn, wn * wn
        predicted = self._phase + self._rate * dt
        innovation = ((measured - predicted + 0.5) % 1.0) - 0.5
        new_cycle = self._measured_prev > 0.75 and measured < 0.25 and predicted % 1.0 > 0.5
        self._measured_prev = measured
        if new_cycle and innovation > 0:  # heel strike seen before the filter got there: reset forward
            new_phase = math.floor(predicted) + 1.0 + measured
        else:
            # Robust weight: a far-off measurement is more likely an ambiguity (knee alone cannot
            # always tell loading response from pre-swing) than a real phase error.
            gain = confidence * dt / (1.0 + (innovation / p.outlier_scale) ** 2)
            new_phase = predicted + k1 * innovation * gain
            self._rate += k2 * innovation * gain
            self._rate = min(max(self._rate, 1.0 / p.max_period_s), 1.0 / p.min_period_s)
        new_phase = max(new_phase, self._phase)  # never backwards: hold while the measurement lags
        self._heel_strikes(self._phase, new_phase, t_s - dt, dt)
        self._phase = new_phase
        beta = min(1.0, dt / p.uncertainty_tau_s)
        self._innov2 += beta * (innovation * innovation - self._innov2)
        return self._publish(True, "ok", joints)

    def _features(self, net: PhaseNet, fresh: dict[str, tuple[float, float]], period: float) -> np.ndarray:
        joints = net.joints
        n = len(joints)
        x = np.empty(n * (2 + len(self._ema[joints[0]])) + 1)
        log_period = x[-1] = math.log(period)
        centre = net.centre_ab
        for i, j in enumerate(joints):
            shift = 0.0 if centre is None else self._centring(
                joints, j, centre[i][0] + centre[i][1] * log_period, period)
            x[i] = fresh[j][0] + shift
            x[n + i] = fresh[j][1] * period
            for k, value in enumerate(self._ema[j]):
                x[(2 + k) * n + i] = value + shift
        return x

    def _centred(self, nets: list[PhaseNet], period: float) -> bool:
        """Whether every centred sub-model knows each joint's offset: a full running window now, or an
        offset measured on an earlier walk. A first lock on uncentred angles could settle on a wrong
        phase that the filter's outlier weighting then keeps (measured: knee +10° → 5.6 % instead of 2.5 %)."""
        for net in nets:
            if net.centre_ab is None:
                continue
            for j in net.joints:
                running = self._means.get(j)
                if (net.joints, j) not in self._offset and (running is None or running.mean(period) is None):
                    return False
        return True

    def _centring(self, net_joints: tuple[str, ...], joint: str, level: float, period: float) -> float:
        """What to add to the joint's angle for a centred sub-model: level - running cycle mean (or,
        before a full window, minus the offset last measured; `centre_level` is the level's formula)."""
        running = self._means.get(joint)
        mean = None if running is None else running.mean(period)
        key = (net_joints, joint)
        if mean is not None:
            self._offset[key] = mean - level
        return -self._offset.get(key, 0.0)

    def _update_history(self, fresh: dict[str, tuple[float, float]], dt: float, period: float,
                        taus: tuple[float, ...]) -> None:
        steps = [ema_step(dt / (tau * period)) for tau in taus]
        for joint, (pos, _vel) in fresh.items():
            self._means.setdefault(joint, RunningMean()).add(pos, dt, period)
            ema, previous = self._ema.get(joint), self._previous.get(joint)
            self._previous[joint] = pos
            if ema is None or len(ema) != len(taus) or previous is None:
                self._ema[joint] = [pos] * len(taus)
                continue
            for k, (decay, gain, slope) in enumerate(steps):
                ema[k] = decay * ema[k] + gain * pos - slope * (pos - previous)

    def _heel_strikes(self, old: float, new: float, t0_s: float, dt: float) -> None:
        if math.floor(new) <= math.floor(old):
            return
        t_cross = t0_s + dt * (math.floor(old) + 1.0 - old) / (new - old)
        if self._last_wrap_s is not None:
            self.last_cycle_s = t_cross - self._last_wrap_s
            self.cycle += 1
        elif self._moving_since_s is not None and t_cross - self._moving_since_s >= FULL_WINDOW * self.period_s:
            # The first heel strike of a track ends a cycle the leg walked entirely while the estimator
            # warmed up (a centred model waits a period): completed, its duration unknown.
            self.last_cycle_s = None
            self.cycle += 1
        self._last_wrap_s = t_cross

    def _unlock(self) -> None:
        self._locked = False
        self._started = getattr(self, "_started", False)
        self._t_ns: int | None = None
        self._rate = 1.0
        self._still_s = 0.0
        self._before_still: tuple[float, int, float | None] | None = None
        self._innov2 = 0.05**2
        self._measured_prev = 0.0
        self._last_wrap_s: float | None = None
        self._moving_since_s: float | None = None  # start of the current spell of motion
        self._ema: dict[str, list[float]] = {}
        self._previous: dict[str, float] = {}  # each joint's angle at the step before
        self._means: dict[str, RunningMean] = {}
        self._warm_s = 0.0

    def silent(self) -> PhaseEstimate:
        """The current estimate, invalid: no knee sample has come for `stale_after_ms`. The track is
        not broken here: when this process itself stalled, the samples of the stall wait in its inbox
        with their own, continuous stamps, and they go on stepping the filter. A real gap breaks it at
        the next sample (`_step`: more than `stale_after_ms` since the last). Breaking it here lost the
        lock at every 50 ms stall of the service, and the leg was held for the relock (1-2 cycles)."""
        return self._publish(False, "stale", self._last.inputs)

    def _invalid(self, t_ns: int, reason: str) -> PhaseEstimate:
        if self._t_ns is None or t_ns - self._t_ns > self.stale_ns:
            self._unlock()  # too long without a usable sample: the track is broken
        return self._publish(False, reason, self._last.inputs)

    def _publish(self, valid: bool, reason: str, joints: tuple[str, ...]) -> PhaseEstimate:
        phase = (self._phase + self.models.phase_offset) % 1.0  # in the site's convention (net.py)
        if phase >= 1.0:  # float rounding of a tiny negative
            phase = 0.0
        self._last = PhaseEstimate(phase, math.sqrt(self._innov2), valid and self._locked, self.cycle,
                                   self.last_cycle_s, reason, joints)
        return self._last
