"""Shared fixtures: a config on a private loopback port, a real embedded router, data paths."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from shared.config import PROJECT_ROOT, Config, load_config

# A developer's own site file (~/.config/exo-hlc/exo.toml, shared/config.py) must not reach the suite's
# processes: they read an empty user config folder instead.
os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="exo-test-xdg-")

DATA_DIR = Path(os.environ.get("EXO_DATA_DIR", PROJECT_ROOT.parent / "shared" / "data"))
SCHREIBER = DATA_DIR / "schreiber2019_strides.parquet"
MOISSENET = DATA_DIR / "moissenet2019_knee_cycles.parquet"
BOVI = DATA_DIR / "bovi2011_group_means.parquet"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    # `make test` builds the HIL guest's kernel beside this suite: a test that waits for it runs last,
    # so the wait overlaps the build instead of holding the rest of the suite back.
    items.sort(key=lambda item: item.get_closest_marker("uml_kernel") is not None)


def wait_for(predicate, timeout: float = 15.0, step: float = 0.02) -> bool:
    """Poll `predicate` until it holds or `timeout` passes; whether it held."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def overrides_for_port(port: int) -> dict[str, object]:
    endpoint = f"tcp/127.0.0.1:{port}"
    # `exo up` starts `exo live` too: its WebSocket port must be private to the test as well.
    return {"zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint], "live.port": free_port()}


def set_args(overrides: dict[str, object]) -> list[str]:
    """`--set` flags for a child `exo` process carrying the same overrides."""
    from shared.config import dump_toml_value

    out: list[str] = []
    for key, value in overrides.items():
        out += ["--set", f"{key}={dump_toml_value(value)}"]
    return out


@pytest.fixture
def port() -> int:
    return free_port()


# The loop's rates in the suite: half the production ones (README, after the two commands). On the CI's 2-core
# machine the loop at its production rates takes most of both cores (`exo up --sim`: bridge ~80 %,
# simulator ~48 %, trajectory ~30 %, phase ~23 %, 2026-12-24), leaving the test itself, the `exo`
# commands it runs and the recorder (nice +5) to starve; the loop's behaviours (holds, faults, commands,
# recording) do not depend on the rate. The production rates run in `make run`, in `exo bench` and in
# test_systemd's installed units.
TEST_RATES: dict[str, object] = {"rates.sim_joint_hz": 100.0, "bridge.state_publish_hz": 100.0,
                                 "rates.control_hz": 100.0}


@pytest.fixture
def overrides(port: int, tmp_path: Path) -> dict[str, object]:
    return {**overrides_for_port(port), "record.dir": str(tmp_path / "rec"), "log.dir": str(tmp_path / "logs"),
            "pilot.state_file": str(tmp_path / "pilot.toml"), **TEST_RATES}


@pytest.fixture
def cfg(overrides: dict[str, object]) -> Config:
    return load_config(overrides=overrides, environ={})


@pytest.fixture
def router(cfg: Config) -> Iterator[object]:
    """A real Zenoh router session in this process, on the test's private port."""
    from shared.node import Node

    node = Node("router", cfg, mode="router")
    yield node
    node.close()


def exo_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "exo", *args]


def run_exo(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run(exo_cmd(*args), capture_output=True, text=True, timeout=timeout, **kw)


def needs_data(*paths: Path):
    missing = [p for p in paths if not p.exists()]
    return pytest.mark.skipif(bool(missing), reason=f"gait data absent: {', '.join(map(str, missing))}")
