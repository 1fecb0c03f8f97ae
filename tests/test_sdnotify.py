"""The sd_notify READY and WATCHDOG messages are really sent, to a socket standing in for systemd's."""

import os
import socket
import subprocess
import time

from conftest import exo_cmd, set_args


def test_ready_then_watchdog_pings_then_stopping(tmp_path, overrides):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(15)
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="200000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(exo_cmd(*set_args(overrides), "router", "--duration", "2"), env=env)
    try:
        got = []
        deadline = time.monotonic() + 20
        while "STOPPING=1" not in got and time.monotonic() < deadline:
            got.append(sock.recv(256).decode())
        assert got[0] == "READY=1"
        assert got.count("WATCHDOG=1") >= 5  # pinged every 100 ms for ~2 s
        assert got[-1] == "STOPPING=1"
    finally:
        assert proc.wait(20) == 0
        sock.close()
