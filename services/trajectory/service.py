"""`exo service trajectory`: the trajectory core as its own process (see core.py)."""

from __future__ import annotations

from services.trajectory.core import TrajectoryCore
from shared.artifact import ModelLoadError
from shared.config import Config
from shared.log import get_logger
from shared.service import run_service


def run(cfg: Config, duration_s: float | None = None) -> int:
    try:
        core = TrajectoryCore(cfg)
    except ModelLoadError as exc:  # missing, corrupt or incompatible artifact: refuse to start
        get_logger("trajectory").error("cannot start", error=str(exc))
        return 2
    return run_service(core, cfg, duration_s)
