"""The HIL suite runs on a real SocketCAN vcan0: tests/hil/run.py provides one (natively or in a
user-mode Linux guest). Without it the session stops with that hint instead of skipping."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import can
import pytest

CHANNEL = "vcan0"
# The user-mode Linux guest's clock mode ("inf-cpu" or "basic", tests/hil/run.py), "" natively. In the
# guest every rate, watchdog and timeout is the production one: on virtual time the one guest CPU
# never falls behind, and every duration a test measures is guest time.
GUEST_TIME_TRAVEL = os.environ.get("EXO_HIL_GUEST", "")
IN_GUEST = bool(GUEST_TIME_TRAVEL)


# The whole loop first, on a guest nothing has loaded yet; the bench (production rates, which
# saturate the guest) last.
FIRST, LAST = "test_loop_socketcan.py", "test_bench.py"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    mine = [item for item in items if here in Path(item.fspath).parents]
    for item in mine:
        item.add_marker(pytest.mark.vcan)
    rank = {FIRST: 0, LAST: 2}
    items.sort(key=lambda item: rank.get(Path(item.fspath).name, 1) if item in mine else 1)


@pytest.fixture(scope="session", autouse=True)
def vcan0() -> str:
    if subprocess.run(["ip", "link", "show", CHANNEL], capture_output=True).returncode != 0:
        pytest.exit(f"no SocketCAN {CHANNEL} here: run `python tests/hil/run.py` (it boots user-mode Linux "
                    "where the kernel has no vcan)", returncode=4)
    missing = [tool for tool in ("candump", "cansend", "cangen", "tc") if shutil.which(tool) is None]
    if missing:
        pytest.exit(f"missing {', '.join(missing)}: bash deploy/system-packages.sh", returncode=4)
    subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True)
    return CHANNEL


@pytest.fixture
def socketcan_overrides(overrides: dict[str, object]) -> dict[str, object]:
    """The test's private Zenoh port and recording folder, and vcan0; production rates."""
    return {**overrides, "can.interface": "socketcan", "can.channel": CHANNEL}


def _heard(bus: can.BusABC, seconds: float) -> set[int]:
    ids, end = set(), time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        if (msg := bus.recv(left)) is not None:
            ids.add(msg.arbitration_id)
    return ids


def _other_processes() -> list[str]:
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit() and int(proc.name) not in (os.getpid(), 1):
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                continue
            if cmdline:
                found.append(f"{proc.name}: {cmdline[:160]}")
    return found


@pytest.fixture(autouse=True)
def quiet_bus(vcan0: str) -> None:
    """Every case starts on a silent vcan0. A frame heard now was sent by a process an earlier case
    left running (the 6.1 guest: test_socket read a node-1 state frame where it had sent node 3's,
    through the bridge's filter, which passes every node's states): such a case fails here, naming
    the ids and the processes, instead of in the next case's assertions."""
    deadline = time.monotonic() + 5.0  # a process still in its clean stop gets that long
    with can.Bus(interface="socketcan", channel=vcan0) as bus:
        while heard := _heard(bus, 0.2):
            if time.monotonic() > deadline:
                pytest.fail(f"{vcan0} not quiet before the case: ids {', '.join(f'0x{i:x}' for i in sorted(heard))} "
                            "still sent by a process an earlier case left running:\n" + "\n".join(_other_processes()))
