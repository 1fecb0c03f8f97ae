"""One loop per machine (issue 33, item 1): a second `exo up`, or a process of a loop started again
beside it, exits 2 with one line and starts nothing; the first loop sees nothing of it."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time

import pytest
from conftest import exo_cmd, set_args
from helpers.stderr_log import StderrLog

from recorder.reader import read_all
from shared import keys
from shared.estop_line import socket_path
from shared.loop_lock import LoopBusyError, LoopLock, loop_tag


def test_a_held_lock_refuses_a_second_holder_and_names_the_first(cfg):
    first = LoopLock(cfg.zenoh, "bridge").acquire()
    try:
        with pytest.raises(LoopBusyError, match=f"PID {os.getpid()}"):
            LoopLock(cfg.zenoh, "bridge").acquire()
        assert LoopLock(cfg.zenoh, "bridge").is_held()
        assert not LoopLock(cfg.zenoh, "phase").is_held(), "each process of a loop has its own lock"
    finally:
        first.release()
    with LoopLock(cfg.zenoh, "bridge"):
        pass  # released: free again


def test_a_lock_dies_with_its_holder(cfg, tmp_path):
    """A SIGKILLed holder leaves no stale lock (flock: the kernel releases it)."""
    child = subprocess.Popen([sys.executable, "-c",
                              "import sys, time\n"
                              "from shared.config import ZenohConfig\n"
                              "from shared.loop_lock import LoopLock\n"
                              f"z = ZenohConfig(router_listen=[], connect={cfg.zenoh.connect!r})\n"
                              "LoopLock(z, 'router').acquire(); print('held', flush=True); time.sleep(60)\n"],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "held"
        assert LoopLock(cfg.zenoh, "router").is_held()
    finally:
        child.kill()
        child.wait(10)
    assert not LoopLock(cfg.zenoh, "router").is_held()


def test_loops_are_told_apart_by_endpoint_and_not_by_protocol():
    assert loop_tag(["tcp/127.0.0.1:7447"]) == loop_tag(["tls/127.0.0.1:7447"])
    assert loop_tag(["tcp/127.0.0.1:7447"]) != loop_tag(["tcp/127.0.0.1:7448"])


def test_the_estop_line_is_private_to_its_loop(cfg):
    """An abstract socket named after the loop (per network namespace), not a shared /tmp file."""
    address = socket_path("", cfg.zenoh.connect)
    assert isinstance(address, str) and address.startswith("\0") and loop_tag(cfg.zenoh.connect) in address
    assert socket_path("", ["tcp/127.0.0.1:1"]) != address


@pytest.mark.slow
def test_a_second_loop_is_refused_and_the_first_sees_nothing_of_it(overrides, tmp_path):
    rec = tmp_path / "first.mcap"
    first = subprocess.Popen(exo_cmd(*set_args(overrides), "up", "--sim", "--duration", "40", "--record", str(rec)),
                             stderr=subprocess.PIPE, text=True)
    log = StderrLog(first)
    try:
        log.wait_for("all processes alive", timeout_s=120)
        t0 = time.monotonic()
        second = subprocess.run(exo_cmd(*set_args(overrides), "up", "--sim", "--no-record", "--duration", "10"),
                                capture_output=True, text=True, timeout=60)
        assert second.returncode == 2, second.stderr[-2000:]
        lines = [line for line in second.stderr.splitlines() if line.startswith("exo up:")]
        assert len(lines) == 1 and f"PID {first.pid}" in lines[0] and "already runs" in lines[0], second.stderr
        assert "process started" not in second.stderr
        alone = subprocess.run(exo_cmd(*set_args(overrides), "bridge"), capture_output=True, text=True, timeout=60)
        assert alone.returncode == 2 and "bridge process already runs" in alone.stderr, alone.stderr[-2000:]
        service = subprocess.run(exo_cmd(*set_args(overrides), "service", "phase"), capture_output=True, text=True,
                                 timeout=60)
        assert service.returncode == 2 and "phase process already runs" in service.stderr, service.stderr[-2000:]
        refused_for = time.monotonic() - t0
        time.sleep(1.0)  # anything the refused ones had sent would have reached the first loop by now
        first.send_signal(2)
        assert first.wait(60) == 0, log.text[-3000:]
    finally:
        if first.poll() is None:
            first.kill()
            first.wait(10)
    messages, _ = read_all(rec)
    health: dict[str, list[float]] = {}
    for m in messages:
        if m.key.startswith(keys.health("")):
            msg = json.loads(m.data)
            health.setdefault(msg["service"], []).append(msg["uptime_s"])
    assert {"bridge", "phase", "period", "trajectory", "sim", "router"} <= set(health), sorted(health)
    for service, uptimes in health.items():  # one instance each: a second one's uptime would restart
        assert all(b >= a for a, b in itertools.pairwise(uptimes)), (service, uptimes[:20])
    faults = [json.loads(m.data) for m in messages if m.key == keys.FAULT]
    # Two simulators or two bridges on one bus show as counter errors (what the first loop logged
    # before the lock); what a loaded machine does to the loop is not this test's (issue 38).
    assert not [f for f in faults if f["code"] == "counter_error"], faults[:5]
    assert refused_for < 60


@pytest.mark.slow
def test_a_loop_runs_again_once_the_first_is_gone(overrides):
    """The lock is the loop's while it runs, not after: a clean stop frees it for the next `exo up`."""
    for _ in range(2):
        done = subprocess.run(exo_cmd(*set_args(overrides), "up", "--sim", "--no-record", "--duration", "2"),
                              capture_output=True, text=True, timeout=180)
        assert done.returncode == 0, done.stderr[-3000:]
