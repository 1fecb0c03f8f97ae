"""`exo service phase`: the phase core as a process (see core.py for what it does)."""

from __future__ import annotations

from services.phase.core import PhaseCore
from services.phase.net import ModelLoadError
from shared.config import Config
from shared.log import get_logger
from shared.service import run_service


def run(cfg: Config, duration_s: float | None = None) -> int:
    log = get_logger("phase")
    try:
        core = PhaseCore(cfg)
    except ModelLoadError as exc:  # missing / corrupt / incompatible artifact: refuse to run on garbage
        log.error("cannot start", error=str(exc))
        return 2
    log.info("model loaded", path=str(cfg.model_path("phase")),
             joint_sets=";".join("+".join(j) for j in core.models.joint_sets))
    return run_service(core, cfg, duration_s)
