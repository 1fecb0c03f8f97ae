"""`exo status`: which processes are alive, message rate per key, health counters, last fault."""

from __future__ import annotations

import argparse
import collections
import json
import threading
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="alive processes, message rates per key, counters, last fault")
    p.add_argument("--window", type=float, default=2.0, help="seconds to listen for rates (default 2)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def collect(cfg, window_s: float) -> dict:
    from shared import keys
    from shared.messages import Fault, Health, PayloadError, decode
    from shared.zenoh_session import open_session

    counts: collections.Counter[str] = collections.Counter()
    health: dict[str, dict] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        with lock:
            counts[key] += 1
        if key.startswith("exo/health/"):
            try:
                msg = decode(Health, sample.payload.to_bytes())
            except PayloadError:
                return
            with lock:
                health[msg.service] = {"state": msg.state, "uptime_s": round(msg.uptime_s, 1),
                                       "counters": msg.counters, "latency_us": msg.latency_us}

    session = open_session(cfg.zenoh)
    try:
        sub = session.declare_subscriber(keys.EVERYTHING, on_sample)
        alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1]
                       for r in session.liveliness().get(keys.ALL_ALIVE, timeout=1.0) if r.ok)
        time.sleep(window_s)
        sub.undeclare()
        fault = None
        for reply in session.get(keys.FAULT, timeout=1.0):
            if reply.ok:
                try:
                    f = decode(Fault, reply.ok.payload.to_bytes())
                    fault = {"service": f.service, "code": f.code, "severity": f.severity, "message": f.message,
                             "active": f.active, "age_s": round((time.monotonic_ns() - f.stamp_ns) / 1e9, 1)}
                except PayloadError:
                    pass
    finally:
        session.close()
    rates = {k: round(n / window_s, 1) for k, n in sorted(counts.items())}
    return {"alive": alive, "rates_hz": rates, "health": health, "last_fault": fault}


def run(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args

    cfg = config_from_args(args)
    try:
        status = collect(cfg, args.window)
    except ConnectionError as exc:
        print(f"exo status: no router reachable ({exc})")
        return 1
    if args.json:
        print(json.dumps(status, indent=2))
        return 0
    print("alive:", ", ".join(status["alive"]) or "(none)")
    print(f"\nmessage rates over {args.window:g} s:")
    for key, rate in status["rates_hz"].items():
        print(f"  {rate:9.1f} Hz  {key}")
    for name, h in sorted(status["health"].items()):
        counters = " ".join(f"{k}={v}" for k, v in sorted(h["counters"].items()) if not k.startswith(("pub:", "rx:")))
        print(f"\n{name}: {h['state']}, up {h['uptime_s']} s  {counters}")
    f = status["last_fault"]
    print("\nlast fault:", "none" if f is None else
          f"{f['code']} ({f['severity']}, {'active' if f['active'] else 'cleared'}) from {f['service']} "
          f"{f['age_s']} s ago: {f['message']}")
    return 0
