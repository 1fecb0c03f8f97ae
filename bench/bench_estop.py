"""E-stop latency from the operator: the moment a command is given → the broadcast stop frame on the bus.

    .venv/bin/python bench/bench_estop.py --runs 50 [--json out/estop.json]

Runs the whole loop (`exo up --sim --no-record`) and a tap on its CAN bus. Each run gives `estop`,
waits for the stop frame, then `stand` (release). Two ways of giving it:
- `one_shot`: `exo pilot command --mode estop` started as a new process (start-up, imports and the
  Zenoh connection count: what a script or a shell gives);
- `console`: one `exo pilot console` kept open, a line written to its stdin (what an operator who
  keeps the console open gets).
And `command`: an ordinary one-shot `exo pilot command --mode walk|stand` (a new process), from its
start to its message arriving on exo/pilot/command at a subscriber of the bench's own.
Reported per way: p50 / p95 / p99 / max in ms over the runs.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import can
import numpy as np

from bench.bench_bridge import _free_port, _set_args
from bench.bench_e2e import _realtime_processes, _wait_until_up
from bench.env import environment, print_and_save
from bridge_can import protocol
from bridge_can.bus import open_bus
from bridge_can.protocol import FrameKind
from shared.config import load_config

STOP_WAIT_S = 10.0


class StopTap(can.Listener):
    def __init__(self) -> None:
        self.stops: list[float] = []
        self.event = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == protocol.BASE_ID[FrameKind.STOP] and not msg.is_error_frame:
            frame = protocol.decode(msg)
            if frame.signals["command"] == protocol.STOP_COMMANDS["stop"]:
                self.stops.append(time.monotonic())
                self.event.set()


def _stats(ms: list[float]) -> dict[str, Any]:
    if not ms:
        return {"n": 0}
    a = np.asarray(ms)
    return {"n": len(a), "p50_ms": float(np.percentile(a, 50)), "p95_ms": float(np.percentile(a, 95)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def bench_estop(runs: int = 50) -> dict[str, Any]:
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides: dict[str, Any] = {"zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint],
                                 "can.options.port": _free_port(socket.AF_INET6, socket.SOCK_DGRAM),
                                 "live.port": _free_port()}
    cfg = load_config(overrides=overrides, environ={})
    exo = [sys.executable, "-m", "exo", *_set_args(overrides)]
    up = subprocess.Popen([*exo, "up", "--sim", "--no-record"], stderr=subprocess.PIPE, text=True)
    tap = StopTap()
    result: dict[str, Any] = {}
    try:
        _wait_until_up(up, _realtime_processes(cfg))
        can_cfg = load_config(overrides={**overrides, "can.interface": "udp_multicast",
                                         "can.channel": cfg.sim.udp_channel}, environ={}).can
        bus = open_bus(can_cfg)
        notifier = can.Notifier(bus, [tap], timeout=0.1)
        try:
            one_shot = lambda mode: subprocess.run([*exo, "pilot", "command", "--mode", mode],  # noqa: E731
                                                   capture_output=True, timeout=30)
            result["one_shot"] = _stats(_runs(runs, tap, one_shot))
            result["command"] = _stats(_command_runs(runs, cfg, one_shot))
            console = subprocess.Popen([*exo, "pilot", "console"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       stderr=subprocess.DEVNULL, text=True)
            console.stdout.readline()  # its prompt: connected
            try:
                result["console"] = _stats(_runs(runs, tap, lambda mode: _write(console, mode)))
            finally:
                console.stdin.close()
                console.wait(10)
        finally:
            notifier.stop()
            bus.shutdown()
    finally:
        up.terminate()
        up.wait(60)
    return result | {"runs": runs, "env": environment()}


def _write(console: subprocess.Popen, mode: str) -> None:
    console.stdin.write(mode + "\n")
    console.stdin.flush()


def _runs(runs: int, tap: StopTap, give) -> list[float]:
    out = []
    for _ in range(runs):
        tap.event.clear()
        t0 = time.monotonic()
        sender = threading.Thread(target=give, args=("estop",))
        sender.start()
        if tap.event.wait(STOP_WAIT_S):
            out.append((tap.stops[-1] - t0) * 1e3)
        sender.join()
        give("stand")  # release: the bridge stops repeating the stop frame
        time.sleep(0.3)
    return out


def _command_runs(runs: int, cfg, give) -> list[float]:
    """Start of `give(mode)` → its message on exo/pilot/command, alternating walk and stand."""
    from shared import keys
    from shared.zenoh_session import open_session

    arrived: list[tuple[float, str]] = []
    event = threading.Event()

    def on_command(sample) -> None:
        arrived.append((time.monotonic(), json.loads(sample.payload.to_bytes())["mode"]))
        event.set()

    session = open_session(cfg.zenoh)
    session.declare_subscriber(keys.PILOT_COMMAND, on_command)
    out = []
    try:
        for i in range(runs):
            mode = ("walk", "stand")[i % 2]
            event.clear()
            t0 = time.monotonic()
            give(mode)
            if event.wait(STOP_WAIT_S) and arrived[-1][1] == mode:
                out.append((arrived[-1][0] - t0) * 1e3)
            time.sleep(0.3)
    finally:
        session.close()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--json")
    args = parser.parse_args()
    print_and_save({"estop": bench_estop(args.runs)}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
