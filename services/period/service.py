"""`exo service period`: the period core on Zenoh (see services/period/core.py)."""

from __future__ import annotations

from services.period.core import PeriodCore
from shared.artifact import ModelLoadError
from shared.config import Config
from shared.log import get_logger
from shared.service import run_service


def run(cfg: Config, duration_s: float | None = None) -> int:
    try:
        core = PeriodCore(cfg)
    except ModelLoadError as exc:  # missing, corrupt or incompatible artifact
        get_logger("period").error("cannot start", error=str(exc))
        return 2
    return run_service(core, cfg, duration_s)
