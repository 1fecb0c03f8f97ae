"""The environment a benchmark ran in: CPU, cores, Python, package versions, git commit."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess

from shared.config import PROJECT_ROOT

PACKAGES = ("exo-hlc", "torch", "numpy", "scipy", "scikit-learn", "eclipse-zenoh", "mcap", "python-can",
            "cantools", "msgspec")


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
    }
