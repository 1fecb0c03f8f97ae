"""`exo status`: the pilot's mode and the e-stop latch first, then the faults by severity, which
processes are alive, message rates per key and health counters.

Exit code 0 when every expected process is alive, none is in `fault` (an e-stop latch is the
bridge in `fault`) and no leg is held while the pilot walks (`held_against_mode`, named in the first
line: what holds, since when, why); 1 otherwise, or when no router answers. Expected: what the supervisor (`exo up`)
says it runs, else the deployment's processes (systemd). Scripts and health checks can use it.
"""

from __future__ import annotations

import argparse
import collections
import json
import threading
import time

# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "a process is missing or in fault, a leg is held against the pilot's mode, or no router is reachable"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="mode, e-stop, faults by severity, processes, rates, counters (exit 1: not ok)")
    p.add_argument("--window", type=float, default=2.0, help="seconds to listen for rates (default 2)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def collect(cfg, window_s: float, asked_ns: int | None = None) -> dict:
    """`asked_ns`: when the operator asked (CLOCK_MONOTONIC), every age is against it; default now."""
    from exo.bus_memory import remembered_faults
    from shared import keys
    from shared.messages import SEVERITY_RANK, Health, PayloadError, WalkCommand, decode
    from shared.node import alive_names
    from shared.zenoh_session import TOOL_CONNECT_TIMEOUT_MS, open_session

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

    session = open_session(cfg.zenoh, connect_timeout_ms=TOOL_CONNECT_TIMEOUT_MS, security=cfg.security,
                           role="status")
    try:
        # Every age against one instant, the moment asked: taken after the rate window (or after this
        # process's start-up, seconds on a loaded machine), the ages ran seconds high.
        as_of_ns = asked_ns if asked_ns is not None else time.monotonic_ns()
        faults = [_fault_dict(f, as_of_ns) for f in remembered_faults(session)]
        command = None
        for reply in session.get(keys.PILOT_COMMAND, timeout=1.0):
            if reply.ok is not None:
                try:
                    c = decode(WalkCommand, reply.ok.payload.to_bytes())
                except PayloadError:
                    continue
                command = {"mode": c.mode, "speed_m_s": c.speed_m_s, "source": c.source,
                           "age_s": _age_s(c.stamp_ns, as_of_ns)}
        sub = session.declare_subscriber(keys.EVERYTHING, on_sample)
        alive = sorted(alive_names(session))
        time.sleep(window_s)
        sub.undeclare()
    finally:
        session.close()
    rates = {k: round(n / window_s, 1) for k, n in sorted(counts.items())}
    status = {"alive": alive, "rates_hz": rates, "health": health, "command": command,
              "faults": sorted(faults, key=lambda f: (-SEVERITY_RANK.get(f["severity"], -1), f["age_s"])),
              "last_fault": faults[-1] if faults else None}
    bridge = health.get("bridge", {}).get("counters", {})
    status["estop_latched"] = bool(bridge.get("estop_latched")) if "bridge" in health else None
    status["expected"] = _expected(health)
    status["missing"] = [n for n in status["expected"] if n not in alive]
    status["in_fault"] = sorted(n for n, h in health.items() if h["state"] == "fault")
    # A leg held while the pilot walks (the trajectory's `held_against_mode`): the loop is not ok.
    status["held"] = [f for f in faults if f["active"] and f["code"] == "held_against_mode"]
    status["ok"] = not status["missing"] and not status["in_fault"] and not status["held"]
    status["live"] = _live(cfg, health)
    return status


def _live(cfg, health: dict[str, dict]) -> dict | None:
    """The Foxglove server (`exo live`) and its clients, from exo/health/live; None when not running."""
    if "live" not in health:
        return None
    c = health["live"]["counters"]
    return {"url": f"ws://{cfg.live.host}:{c.get('port', cfg.live.port)}", "state": health["live"]["state"],
            "listening": bool(c.get("listening")), "clients": c.get("clients", 0),
            "clients_subscribed": c.get("clients_subscribed", 0), "subscriptions": c.get("subscriptions", 0),
            "allow_commands": bool(c.get("allow_commands"))}


def _age_s(stamp_ns: int, as_of_ns: int) -> float:
    return round(max(as_of_ns - stamp_ns, 0) / 1e9, 1)


def _fault_dict(f, as_of_ns: int) -> dict:
    return {"service": f.service, "code": f.code, "severity": f.severity, "message": f.message, "active": f.active,
            "leg": f.leg, "joint": f.joint, "age_s": _age_s(f.stamp_ns, as_of_ns)}


def _expected(health: dict[str, dict]) -> list[str]:
    supervisor = health.get("supervisor", {}).get("counters", {})
    names = [k.split(":", 1)[1] for k in supervisor if k.startswith("expected:")]
    if names:
        return sorted(names)
    from shared.processes import units

    return [p.name for p in units()]  # without a supervisor (systemd): the deployed processes


def headline(status: dict) -> str:
    c = status["command"]
    mode = "mode: unknown (no pilot command yet)" if c is None else (
        f"mode: {c['mode']}" + (f" {c['speed_m_s']:.2f} m/s" if c["mode"] == "walk" else "")
        + f" (from {c['source']}, {c['age_s']} s ago)")
    latch = {True: "E-STOP LATCHED (release: exo pilot command --mode stand)", False: "e-stop: clear",
             None: "e-stop: unknown (no bridge health)"}[status["estop_latched"]]
    verdict = "ok" if status["ok"] else "NOT OK: " + "; ".join(
        ([f"missing {', '.join(status['missing'])}"] if status["missing"] else [])
        + ([f"in fault {', '.join(status['in_fault'])}"] if status["in_fault"] else [])
        + [f"{f['message']} (since {f['age_s']} s ago)" for f in status.get("held", [])])
    return f"{mode} · {latch} · {verdict}"


def run(args: argparse.Namespace) -> int:
    from exo.cli import config_from_args

    asked_ns = time.monotonic_ns()
    cfg = config_from_args(args)
    try:
        status = collect(cfg, args.window, asked_ns)
    except ConnectionError:
        from shared.zenoh_session import unreachable

        print(f"exo status: {unreachable(cfg.zenoh, cfg.security, 'status')}")
        return 1
    if args.json:
        print(json.dumps(status, indent=2))
        return 0 if status["ok"] else 1
    print(headline(status))
    active = [f for f in status["faults"] if f["active"]]
    print("\nactive faults, most severe first:" if active else "\nactive faults: none")
    for f in active:
        where = " ".join(x for x in (f["leg"], f["joint"]) if x)
        print(f"  {f['severity']:7s} {f['code']} from {f['service']}{' ' + where if where else ''},"
              f" {f['age_s']} s ago: {f['message']}")
    print("\nalive:", ", ".join(status["alive"]) or "(none)")
    live = status["live"]
    if live is not None:
        print(f"live: {live['url']}" + ("" if live["listening"] else " (not listening)")
              + f", {live['clients']} clients ({live['clients_subscribed']} subscribed,"
              f" {live['subscriptions']} subscriptions), console commands {'on' if live['allow_commands'] else 'off'}")
    print(f"\nmessage rates over {args.window:g} s:")
    for key, rate in status["rates_hz"].items():
        print(f"  {rate:9.1f} Hz  {key}")
    for name, h in sorted(status["health"].items()):
        counters = " ".join(f"{k}={v}" for k, v in sorted(h["counters"].items())
                            if not k.startswith(("pub:", "rx:", "expected:")))
        print(f"\n{name}: {h['state']}, up {h['uptime_s']} s  {counters}")
    f = status["last_fault"]
    print("\nlast fault:", "none" if f is None else
          f"{f['code']} ({f['severity']}, {'active' if f['active'] else 'cleared'}) from {f['service']} "
          f"{f['age_s']} s ago: {f['message']}")
    return 0 if status["ok"] else 1
