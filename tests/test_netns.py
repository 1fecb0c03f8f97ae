"""`exo up --sim` in a network namespace with only a loopback interface (a CI container, a laptop
without a network; issue 35): where no simulated bus can carry a frame it says why in one line and
exits 2 before starting anything (it restarted the simulator every 8 s with a traceback); where the
loopback carries IPv4 multicast it picks a group on lo, names it in the log, and the loop walks."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator

import pytest
from conftest import PROJECT_ROOT, set_args

from recorder.reader import read_all
from shared import keys


def _netns_reason() -> str | None:
    if shutil.which("ip") is None:
        return "no `ip` (iproute2)"
    probe = f"exo-probe-{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"network namespaces not permitted here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


pytestmark = pytest.mark.skipif(_netns_reason() is not None, reason=f"ip netns: {_netns_reason()}")


@pytest.fixture
def netns() -> Iterator[str]:
    """A fresh namespace: only `lo`, up (no multicast flag, no routes but the loopback's)."""
    name = f"exo-lo-{uuid.uuid4().hex[:8]}"
    subprocess.run(["ip", "netns", "add", name], check=True)
    subprocess.run(["ip", "-n", name, "link", "set", "lo", "up"], check=True)
    yield name
    subprocess.run(["ip", "netns", "del", name], capture_output=True)


def _up(netns: str, overrides: dict, *args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    cmd = ["ip", "netns", "exec", netns, sys.executable, "-m", "exo", *set_args(overrides), "up", "--sim", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=PROJECT_ROOT)


def test_no_bus_in_a_loopback_only_namespace_is_one_line_and_exit_2(netns, overrides):
    done = _up(netns, overrides, "--no-record", "--duration", "5", timeout=120)
    lines = [line for line in done.stderr.splitlines() if line.startswith("exo up:")]
    assert done.returncode == 2, done.stderr[-2000:]
    assert len(lines) == 1 and "simulated CAN bus cannot be opened" in lines[0] and "multicast on" in lines[0], lines
    assert "process started" not in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_the_loop_walks_in_a_loopback_only_namespace_whose_lo_carries_multicast(netns, overrides, tmp_path):
    subprocess.run(["ip", "-n", netns, "link", "set", "lo", "multicast", "on"], check=True)
    subprocess.run(["ip", "-n", netns, "route", "add", "239.0.0.0/8", "dev", "lo"], check=True)
    rec = tmp_path / "ns.mcap"
    done = _up(netns, overrides, "--duration", "15", "--record", str(rec), timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "udp_multicast 239.74.163.2 on lo" in done.stderr, done.stderr[-3000:]
    messages, _ = read_all(rec)
    tracking = [m for m in messages if m.key == keys.joint_setpoint("left", "knee_flexion")
                and json.loads(m.data)["mode"] == "track"]
    assert len(tracking) > 500, f"{len(tracking)} track setpoints: the loop did not walk"
