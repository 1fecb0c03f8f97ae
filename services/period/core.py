"""PeriodCore: the period service's logic (no Zenoh, no wall clock; time is the `t_ns` it is given).

The GPR prior for (profile, commanded speed) seeds a Kalman filter that fuses the cycle durations
the phase estimator reports. A new speed or profile resets the filter to the new prior, and only
cycles that *started* after that reset are fused (a cycle straddling a change measures neither).
`exo/gait/period` is published on every change and at `rates.period_publish_hz`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.period.adapt import PeriodAdapter
from services.period.gp import load_period_model
from shared import keys
from shared.artifact import ModelLoadError
from shared.config import Config
from shared.log import get_logger
from shared.messages import GaitPhase, Message, PilotProfile, WalkCommand
from shared.pilot_state import PROFILE_FIELDS, PilotStateError, config_profile, read_profile
from shared.service import Output

__all__ = ["ModelLoadError", "PeriodCore"]

MAX_OBSERVATION_AGE_NS = 1_000_000_000  # a cycle report older than this on arrival is not fused


class PeriodCore:
    name = "period"
    inputs = (keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.ALL_GAIT_PHASES)

    def __init__(self, cfg: Config, model_dir: Path | None = None) -> None:
        path = (Path(model_dir) / cfg.models.period) if model_dir else cfg.model_path("period")
        self.model, self.settings, _ = load_period_model(path)
        self.tick_hz = cfg.rates.period_publish_hz
        self.log = get_logger("period")
        try:
            self.profile, source = read_profile(cfg)
        except PilotStateError as exc:
            self.log.warning("pilot state ignored, using the config's pilot", error=str(exc))
            self.profile, source = config_profile(cfg), "config"
        self.log.info("default pilot", source=source, **self.profile)
        self.speed_m_s = cfg.pilot.speed_m_s
        self.counters: dict[str, int] = {k: 0 for k in ("observations", "fused", "outliers", "stale", "resets")}
        self._last_cycle: dict[str, int] = {}
        self._reset_ns = 0
        self.extrapolated = False
        self.adapter = PeriodAdapter(self.settings)
        self._new_prior(0)

    # -- the prior -----------------------------------------------------------------------------
    def _new_prior(self, t_ns: int) -> None:
        prior_s, _std_s, log_std, extrapolated = self.model.predict_one(speed_m_s=self.speed_m_s, **self.profile)
        if extrapolated and not self.extrapolated:
            self.log.warning("period prior extrapolated: outside the training range, std inflated and clamped",
                             speed_m_s=self.speed_m_s, prior_s=round(prior_s, 3), **self.profile)
        self.extrapolated = extrapolated
        self.adapter.reset(prior_s, log_std)
        self._reset_ns = t_ns
        self.counters["resets"] += 1

    # -- inputs --------------------------------------------------------------------------------
    def handle(self, key: str, msg: Message, t_ns: int) -> list[Output]:
        if isinstance(msg, PilotProfile):
            profile = {k: getattr(msg, k) for k in PROFILE_FIELDS}
            if profile == self.profile:
                return []
            self.profile = profile
            self._new_prior(t_ns)
            return [self._output()]
        if isinstance(msg, WalkCommand):
            if msg.speed_m_s == self.speed_m_s:
                return []
            self.speed_m_s = msg.speed_m_s
            self._new_prior(t_ns)
            return [self._output()]
        if isinstance(msg, GaitPhase):
            return self._on_phase(msg, t_ns)
        return []

    def _on_phase(self, msg: GaitPhase, t_ns: int) -> list[Output]:
        previous = self._last_cycle.get(msg.leg)
        self._last_cycle[msg.leg] = msg.cycle
        if previous is None or msg.cycle <= previous or msg.last_cycle_s is None:
            return []  # no newly completed cycle (or the first report of this leg: its cycle is unknown)
        self.counters["observations"] += 1
        if t_ns - msg.stamp_ns > MAX_OBSERVATION_AGE_NS:
            self.counters["stale"] += 1
            return []
        if msg.stamp_ns - int(msg.last_cycle_s * 1e9) < self._reset_ns:
            return []  # the cycle began before the last speed/profile change
        if not self.adapter.observe(msg.last_cycle_s):
            self.counters["outliers"] += 1
            return []
        self.counters["fused"] += 1
        return [self._output()]

    def tick(self, t_ns: int) -> list[Output]:
        return [self._output()]

    def _output(self) -> Output:
        a = self.adapter
        return keys.GAIT_PERIOD, {
            "period_s": a.period_s, "std_s": a.std_s, "prior_s": a.prior_s,
            "prior_std_s": a.prior_s * a.prior_log_std, "speed_m_s": self.speed_m_s,
            "adapted_cycles": a.adapted, "extrapolated": self.extrapolated,
        }

    def health(self) -> dict[str, Any]:
        counters = {**self.counters, "relocks": self.adapter.relocks}
        return {"counters": counters, "state": "degraded" if self.extrapolated else "ok"}
