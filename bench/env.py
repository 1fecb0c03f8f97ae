"""The environment a benchmark ran in: CPU, cores, Python, package versions, git commit."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
from pathlib import Path

from shared.config import PROJECT_ROOT

PACKAGES = ("exo-hlc", "torch", "numpy", "scipy", "scikit-learn", "eclipse-zenoh", "mcap", "python-can",
            "cantools", "msgspec")


def print_and_save(result: dict, json_path: str | Path | None) -> None:
    """A benchmark's result as indented JSON on stdout, and in `json_path` when given."""
    text = json.dumps(result, indent=2)
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(text + "\n")
    print(text)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.TimeoutExpired):
        return None


def environment() -> dict:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
        "git_commit": git_commit(),
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE"),
        "realtime": realtime(),
    }


def realtime() -> dict:
    """Whether `exo up` could put the control path on SCHED_FIFO here (the latency rows depend on it)."""
    from shared.config import load_config
    from shared.scheduling import realtime_permitted

    priority = load_config().scheduling.realtime_priority
    permitted = realtime_permitted()
    return {"priority": priority, "permitted": permitted, "in_use": permitted and priority > 0}
