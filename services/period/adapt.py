"""Online adaptation: the GPR prior fused with the stride times the phase estimator observes.

A scalar Kalman filter on x = log(period). The prior's predictive log-std s (from the GPR) is the
spread of *strides* of a new pilot, so the state starts with variance s² − r² (r: stride-to-stride
noise) and every published std is predictive again: period · sqrt(P + r²). Between strides the
state diffuses by q (cadence drifts slowly). An observation outside the plausible range or more
than `gate_sigma` predictive σ from the state is rejected and counted; if `relock_after` rejected
observations in a row agree with each other, the prior was wrong, and the filter re-initialises on them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class AdaptSettings:
    process_std_log: float = 0.01  # drift of log-period per stride
    obs_std_log: float = 0.03  # stride-to-stride variability (log), measured in training
    gate_sigma: float = 3.0
    relock_after: int = 3
    min_s: float = 0.7
    max_s: float = 5.0


@dataclass
class PeriodAdapter:
    settings: AdaptSettings
    x: float = 0.0  # log-period estimate
    var: float = 0.0  # its variance
    prior_s: float = 1.0
    prior_log_std: float = 0.1
    adapted: int = 0  # accepted observations since the last reset
    outliers: int = 0  # rejected observations, in total
    relocks: int = 0
    _pending: list[float] = field(default_factory=list)

    @classmethod
    def from_prior(cls, prior_s: float, prior_log_std: float, settings: AdaptSettings) -> PeriodAdapter:
        adapter = cls(settings)
        adapter.reset(prior_s, prior_log_std)
        return adapter

    def reset(self, prior_s: float, prior_log_std: float) -> None:
        """A new prior (speed or profile change): forget what this pilot did at the old one."""
        r2 = self.settings.obs_std_log**2
        self.prior_s, self.prior_log_std = prior_s, prior_log_std
        self.x = math.log(prior_s)
        self.var = max(prior_log_std**2 - r2, 0.25 * r2)
        self.adapted = 0
        self._pending.clear()

    @property
    def period_s(self) -> float:
        return math.exp(self.x)

    @property
    def log_std(self) -> float:
        return math.sqrt(self.var + self.settings.obs_std_log**2)

    @property
    def std_s(self) -> float:
        return self.period_s * self.log_std

    def observe(self, cycle_s: float) -> bool:
        """Fuse one observed cycle duration; False when it was rejected as an outlier."""
        s = self.settings
        if not (math.isfinite(cycle_s) and s.min_s <= cycle_s <= s.max_s):
            self.outliers += 1
            return False
        z = math.log(cycle_s)
        predicted_var = self.var + s.process_std_log**2
        innovation_var = predicted_var + s.obs_std_log**2
        if abs(z - self.x) > s.gate_sigma * math.sqrt(innovation_var):
            self.outliers += 1
            self._pending.append(z)
            self._relock_if_consistent()
            return False
        self._pending.clear()
        gain = predicted_var / innovation_var
        self.x += gain * (z - self.x)
        self.var = (1.0 - gain) * predicted_var
        self.adapted += 1
        return True

    def _relock_if_consistent(self) -> None:
        recent = self._pending[-self.settings.relock_after:]
        if len(recent) < self.settings.relock_after:
            return
        mean = sum(recent) / len(recent)
        if max(abs(z - mean) for z in recent) <= self.settings.gate_sigma * self.settings.obs_std_log:
            self.x = mean
            self.var = self.settings.obs_std_log**2 / len(recent)
            self.adapted = len(recent)
            self.relocks += 1
            self._pending.clear()


def adapted_estimate(prior_s: float, prior_log_std: float, observed_s: list[float], settings: AdaptSettings) -> float:
    """The period after fusing `observed_s` (in order) into the prior: the evaluation's protocol."""
    adapter = PeriodAdapter.from_prior(prior_s, prior_log_std, settings)
    for value in observed_s:
        adapter.observe(value)
    return adapter.period_s
