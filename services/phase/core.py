"""`PhaseCore`: the phase service's logic (no Zenoh, no wall clock), online and offline alike.

The bridge publishes one `JointState` per joint (500 Hz each). The core keeps each leg's latest
sample per joint and steps that leg's estimator on every KNEE sample (the one joint every
sub-model needs), with the latest hip samples; a hip sample older than `phase.stale_after_ms`
drops the leg to the knee-only sub-model. The estimate is published on the same call, stamped
with the knee sample's `stamp_ns` as `input_stamp_ns` (the causal chain CAN frame → phase). The
estimator's clock is the samples' own stamps (jitter of the input thread's wake-up does not
enter the cadence); a knee sample that reached us later than `stale_after_ms` still steps the filter but is
published invalid. A joint whose status reports a fault is ignored. `tick` (20 Hz) publishes an
invalid estimate for a leg whose knee has gone silent, so consumers see the loss, not just silence;
the samples' own stamps decide whether the track broke (`StreamingPhaseEstimator.silent`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.phase.estimator import JointSample, StreamingPhaseEstimator
from services.phase.net import KNEE_ONLY, ModelLoadError, load_model_set
from shared import keys
from shared.config import Config
from shared.messages import STATUS_FAULT_MASK, GaitPeriod, JointState, Message
from shared.service import Output

STEP_JOINT = "knee_flexion"


class PhaseCore:
    name = "phase"
    inputs = (keys.ALL_JOINT_STATES, keys.GAIT_PERIOD)
    tick_hz = 20.0

    def __init__(self, cfg: Config, model_dir: Path | None = None) -> None:
        path = Path(model_dir or cfg.resolve(cfg.models.dir)) / cfg.models.phase
        self.models, self.header = load_model_set(path)
        if self.models.select(KNEE_ONLY) is None:
            raise ModelLoadError(f"{path}: phase model has no knee-only sub-model — retrain with `exo train phase`")
        self.stale_ns = int(cfg.phase.stale_after_ms * 1e6)
        self.estimators = {leg: StreamingPhaseEstimator(self.models, cfg) for leg in keys.LEGS}
        self.latest: dict[str, dict[str, JointSample]] = {leg: {} for leg in keys.LEGS}
        self.knee_stamp: dict[str, int | None] = {leg: None for leg in keys.LEGS}
        self.silent: dict[str, bool] = {leg: False for leg in keys.LEGS}
        self.counters: dict[str, int] = {}
        self.out_keys = {leg: keys.gait_phase(leg) for leg in keys.LEGS}

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def handle(self, key: str, msg: Message, t_ns: int) -> list[Output]:
        if isinstance(msg, GaitPeriod):
            for est in self.estimators.values():
                est.set_period(msg.period_s)
            return []
        if not isinstance(msg, JointState):
            return []
        latest = self.latest[msg.leg]
        if msg.status & STATUS_FAULT_MASK:
            latest.pop(msg.joint, None)
            self._count(f"faulted:{msg.joint}")
        else:
            latest[msg.joint] = (msg.position_rad, msg.velocity_rad_s, msg.stamp_ns)
        if msg.joint != STEP_JOINT:
            return []
        self.knee_stamp[msg.leg] = msg.stamp_ns
        self.silent[msg.leg] = False
        est = self.estimators[msg.leg].update(msg.stamp_ns, latest)
        late = t_ns - msg.stamp_ns > self.stale_ns
        if late:
            self._count("late_input")
        if not est.valid:
            self._count(f"invalid:{est.reason}")
        return [(self.out_keys[msg.leg], {
            "leg": msg.leg, "phase": est.phase, "uncertainty": est.uncertainty, "valid": est.valid and not late,
            "cycle": est.cycle, "last_cycle_s": est.last_cycle_s, "input_stamp_ns": msg.stamp_ns,
            "phase_offset": self.models.phase_offset})]

    def tick(self, t_ns: int) -> list[Output]:
        out = []
        for leg, stamp in self.knee_stamp.items():
            if stamp is not None and t_ns - stamp > self.stale_ns:
                if not self.silent[leg]:
                    self._count(f"silent:{leg}")
                self.silent[leg] = True
                est = self.estimators[leg].silent()
                out.append((self.out_keys[leg], {"leg": leg, "phase": est.phase, "uncertainty": est.uncertainty,
                                                 "valid": False, "cycle": est.cycle,
                                                 "last_cycle_s": est.last_cycle_s,
                                                 "phase_offset": self.models.phase_offset}))
        return out

    def health(self) -> dict[str, Any]:
        state = "degraded" if any(self.silent.values()) else "ok"
        return {"counters": dict(self.counters), "state": state}
