"""What authentication costs on loopback: the round trip of one small sample between two Zenoh
clients through a router (client A puts, client B answers, A measures), for plain TCP, TCP with
user/password authentication, and mutual TLS with the per-role certificates (docs/security.md).

    .venv/bin/python bench/bench_secure.py [--samples 2000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bench.bench_bridge import _free_port
from bench.env import print_and_save


def _config(mode: str, endpoint: str, kind: str, pki: Path, role: str) -> zenoh.Config:
    from shared.security import tls_config

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([endpoint]))
    if kind == "tls":
        c.insert_json5("transport/link/tls", json.dumps(tls_config(pki, role, mode == "router")))
    if kind == "usrpwd":
        auth = {"dictionary_file": str(pki / "users.txt")} if mode == "router" else {"user": role, "password": "pw"}
        c.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return c


def _round_trips(kind: str, pki: Path, samples: int) -> dict[str, float]:
    port = _free_port()
    endpoint = f"{'tls' if kind == 'tls' else 'tcp'}/127.0.0.1:{port}"
    router = zenoh.open(_config("router", endpoint, kind, pki, "router"))
    a = zenoh.open(_config("client", endpoint, kind, pki, "bridge"))
    b = zenoh.open(_config("client", endpoint, kind, pki, "phase"))
    got = threading.Event()
    pong = a.declare_subscriber("bench/pong", lambda _s: got.set())
    answer = b.declare_publisher("bench/pong", express=True)
    ping_sub = b.declare_subscriber("bench/ping", lambda s: answer.put(s.payload))
    ping = a.declare_publisher("bench/ping", express=True)
    time.sleep(0.5)
    rtt_us = []
    payload = b"x" * 200  # about one JointState
    for i in range(samples + 100):
        got.clear()
        t = time.perf_counter_ns()
        ping.put(payload)
        if not got.wait(1.0):
            continue
        if i >= 100:  # warm-up
            rtt_us.append((time.perf_counter_ns() - t) / 1e3)
        time.sleep(0.001)
    for x in (pong, ping_sub):
        x.undeclare()
    for s in (a, b, router):
        s.close()
    arr = np.asarray(rtt_us)
    return {"p50_us": round(float(np.percentile(arr, 50)), 1), "p99_us": round(float(np.percentile(arr, 99)), 1),
            "n": len(arr)}


def bench_secure(samples: int = 2000) -> dict[str, Any]:
    from exo.certs import DEFAULT_HOSTS, init

    with tempfile.TemporaryDirectory() as tmp:
        pki = Path(tmp)
        init(pki, list(DEFAULT_HOSTS), days=1)
        (pki / "users.txt").write_text("bridge:pw\nphase:pw\n")
        return {kind: _round_trips(kind, pki, samples) for kind in ("tcp", "usrpwd", "tls")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--json", help="write {'auth_round_trip': ...} here")
    args = parser.parse_args()
    print_and_save({"auth_round_trip": bench_secure(args.samples)}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
