"""End-to-end latency of the whole loop (`exo up --sim`): CAN frame arrival at the bridge → phase
published, and → the setpoint that used that phase sent on the bus.

Both follow the causal stamps: `GaitPhase.input_stamp_ns` is the `stamp_ns` of the joint state the
bridge published on the frame's arrival; the trajectory service copies it into each
`JointSetpoint.input_stamp_ns`, and the bridge measures `now - input_stamp_ns` when it puts that
setpoint on the bus (`latency_us.can_to_setpoint_p50/p99` in `exo/health/bridge`).

    .venv/bin/python bench/bench_e2e.py --seconds 20 [--json out.json]
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from bench.bench_bridge import _free_port, _set_args
from bench.env import print_and_save
from shared import keys
from shared.config import load_config
from shared.messages import GaitPhase, Health
from shared.node import Node


def _stats(values_us: list[float]) -> dict[str, float]:
    if not values_us:
        return {"p50": float("nan"), "p99": float("nan"), "n": 0}
    arr = np.asarray(values_us)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)), "n": len(arr)}


def bench_e2e(seconds: float = 20.0, warmup_s: float = 5.0) -> dict[str, Any]:
    """The `latency` section of `exo bench --json`."""
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides: dict[str, Any] = {
        "zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint], "rates.health_hz": 2.0,
        "can.udp_port": _free_port(socket.AF_INET6, socket.SOCK_DGRAM),
    }
    cfg = load_config(overrides=overrides, environ={})
    cmd = [sys.executable, "-m", "exo", *_set_args(overrides), "up", "--sim",
           "--no-record"]
    up = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    phase_us: list[float] = []
    bridge_health: list[Health] = []
    lock = threading.Lock()
    recording = threading.Event()
    try:
        _wait_until_up(up, _realtime_processes(load_config(overrides=overrides)))  # the children read the environment
        with Node("bench", load_config(overrides=overrides, environ={})) as node:
            def on_phase(msg: GaitPhase, _key: str) -> None:
                if recording.is_set() and msg.valid and msg.input_stamp_ns:
                    with lock:
                        phase_us.append((msg.stamp_ns - msg.input_stamp_ns) / 1e3)

            node.subscribe(keys.ALL_GAIT_PHASES, on_phase)
            node.subscribe(keys.health("bridge"), lambda m, _k: bridge_health.append(m))
            time.sleep(warmup_s)
            recording.set()
            first_health = len(bridge_health)
            time.sleep(seconds)
            recording.clear()
    finally:
        up.terminate()
        up.wait(60)
    last = bridge_health[-1] if len(bridge_health) > first_health else None
    setpoint = {"p50": float("nan"), "p99": float("nan")}
    if last is not None:
        setpoint = {"p50": last.latency_us.get("can_to_setpoint_p50", float("nan")),
                    "p99": last.latency_us.get("can_to_setpoint_p99", float("nan"))}
    return {"can_to_phase_us": _stats(phase_us), "can_to_setpoint_us": setpoint,
            "seconds": seconds, "endpoint": cfg.zenoh.connect[0]}


def _wait_until_up(up: subprocess.Popen, realtime_processes: int = 0, timeout_s: float = 120.0) -> None:
    """Until every process is alive and each real-time one has switched (or said it may not): the
    measurement must not start while a service still runs its start-up in normal scheduling."""
    deadline = time.monotonic() + timeout_s
    log, alive, switched = "", False, 0
    while time.monotonic() < deadline:
        line = up.stderr.readline()
        if not line:
            raise RuntimeError(f"exo up ended before it was up:\n{log[-2000:]}")
        log += line
        alive = alive or "all processes alive" in line
        switched += 'event="real-time scheduling' in line  # "... scheduling" or "... scheduling refused ..."
        if alive and switched >= realtime_processes:
            threading.Thread(target=lambda: [None for _ in up.stderr], daemon=True).start()  # keep draining
            return
    raise RuntimeError("exo up did not come up in time")


def _realtime_processes(cfg) -> int:
    """How many processes of `exo up --sim --no-record` turn real-time (or log that they may not)."""
    from exo.supervisor import process_specs
    from shared import scheduling

    if cfg.scheduling.realtime_priority <= 0:
        return 0
    return sum(scheduling.for_process(s.name).realtime for s in process_specs(cfg, sim=True, record=None))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--json", help="write {'latency': ...} here")
    args = parser.parse_args()
    print_and_save({"latency": bench_e2e(args.seconds)}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
