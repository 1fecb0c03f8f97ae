"""Bridge throughput: `exo sim pcb` (6 joints x 500 Hz state frames + heartbeats) and `exo bridge` as
separate processes on udp_multicast (or `--can`, e.g. socketcan:vcan0), setpoints for all six joints
at the control rate from this process, for `--seconds` (default 60). Loss = frames the simulator sent
minus frames the bridge took in (both from their final health counters); CPU share = the bridge
process's CPU time / wall time.

    .venv/bin/python bench/bench_bridge.py --seconds 60 [--can socketcan:vcan0] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from typing import Any

from bench.env import print_and_save
from shared import keys
from shared.config import dump_toml_value, load_config
from shared.messages import Health
from shared.node import Node

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _free_port(family: int = socket.AF_INET, kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(family, kind) as s:
        s.bind(("127.0.0.1", 0) if family == socket.AF_INET else ("::", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime + stime


def _set_args(overrides: dict[str, Any]) -> list[str]:
    return [a for k, v in overrides.items() for a in ("--set", f"{k}={dump_toml_value(v)}")]


PCB_STATE_HZ = 500.0  # the real PCBs' rate (docs/can_protocol.md), not the simulator's default


def bench_bridge(seconds: float = 60.0, can: str | None = None,
                 settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """The `bridge` section of `exo bench --json`; `can` (e.g. socketcan:vcan0) instead of udp_multicast,
    `settings`: further config overrides (tests/hil: no real-time scheduling in the one-CPU guest)."""
    from bridge_can.bus import can_overrides

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    base = load_config(environ={})
    overrides: dict[str, Any] = {
        "zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint], "rates.health_hz": 2.0,
        "rates.sim_joint_hz": PCB_STATE_HZ,
        **can_overrides(can or "udp_multicast", base.sim.udp_channel), **(settings or {}),
    }
    if overrides["can.interface"] == "udp_multicast":
        overrides["can.options.port"] = _free_port(socket.AF_INET6, socket.SOCK_DGRAM)
    cfg = load_config(overrides=overrides, environ={})
    exo = [sys.executable, "-m", "exo", *_set_args(overrides), "--log-level", "WARNING"]
    health: dict[str, Health] = {}
    with Node("router", cfg, mode="router"), Node("bench", cfg) as node:
        node.subscribe(keys.ALL_HEALTH, lambda m, _k: health.__setitem__(m.service, m))
        bridge = subprocess.Popen([*exo, "bridge"])
        sim = None
        try:
            _wait_for_health(health, "bridge")  # listening before the first frame is sent
            sim = subprocess.Popen([*exo, "sim", "pcb", "--mode", "track", "--no-announce"])
            _wait_for_health(health, "sim")
            time.sleep(1.0)  # both running, first frames through
            stop = threading.Event()
            sent = _stream_setpoints(node, cfg.rates.control_hz, stop)
            cpu0, t0 = _cpu_s(bridge.pid), time.monotonic()
            in0 = health["bridge"].counters.get("frames_in", 0)
            time.sleep(seconds)
            cpu1, t1 = _cpu_s(bridge.pid), time.monotonic()
            in1 = health["bridge"].counters.get("frames_in", 0)
            stop.set()
            time.sleep(0.2)
            sim.terminate()
            sim.wait(10)
            time.sleep(0.5)  # the bridge drains the last frames
            bridge.terminate()
            bridge.wait(10)
            time.sleep(0.3)  # final health of both
        finally:
            for p in (sim, bridge):
                if p is not None and p.poll() is None:
                    p.kill()
    b, s = health["bridge"].counters, health["sim"].counters
    return {
        "can": f"{cfg.can.interface}:{cfg.can.channel}",
        "seconds": round(t1 - t0, 2),
        "frames_per_s": round((in1 - in0) / (t1 - t0), 1),
        "lost": max(0, s.get("frames_out", 0) - b.get("frames_in", 0)),
        "cpu_share": round((cpu1 - cpu0) / (t1 - t0), 3),
        "sim_frames_out": s.get("frames_out", 0),
        "bridge_frames_in": b.get("frames_in", 0),
        "bridge_dropped": b.get("dropped", 0),
        "setpoints_published": sent[0],
        "setpoints_sent": b.get("setpoints_sent", 0),
        "setpoints_on_bus_at_sim": s.get("setpoints_in", 0),
        "stale": b.get("stale", 0),
        "can_to_state_us": {"p50": health["bridge"].latency_us.get("can_to_state_p50"),
                            "p99": health["bridge"].latency_us.get("can_to_state_p99")},
    }


def _wait_for_health(health: dict[str, Health], name: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while name not in health:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{name} never reported health")
        time.sleep(0.05)


def _stream_setpoints(node: Node, rate_hz: float, stop: threading.Event) -> list[int]:
    """All six joints at `rate_hz` on absolute deadlines; a slow sine inside every joint's range."""
    pubs = {lj: node.publisher(keys.joint_setpoint(*lj)) for lj in keys.ALL_JOINTS}
    sent = [0]

    def loop() -> None:
        import math

        period, start = 1.0 / rate_hz, time.monotonic()
        deadline = start
        while not stop.is_set():
            t = time.monotonic() - start
            for lj, pub in pubs.items():
                pub.put(leg=lj[0], joint=lj[1], position_rad=0.1 * math.sin(2 * math.pi * t), velocity_rad_s=0.0)
                sent[0] += 1
            deadline += period
            stop.wait(max(0.0, deadline - time.monotonic()))

    threading.Thread(target=loop, daemon=True).start()
    return sent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--json", help="write {'bridge': ...} here")
    parser.add_argument("--can", metavar="INTERFACE:CHANNEL", help="e.g. socketcan:vcan0 (default udp_multicast)")
    args = parser.parse_args()
    print_and_save({"bridge": bench_bridge(args.seconds, args.can)}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
