"""End-to-end latency of the whole loop (`exo up --sim`): CAN frame arrival at the bridge → phase
published, and → the setpoint that used that phase sent on the bus.

Both follow the causal stamps: `GaitPhase.input_stamp_ns` is the `stamp_ns` of the joint state the
bridge published on the frame's arrival; the trajectory service copies it into each
`JointSetpoint.input_stamp_ns`, and the bridge measures `now - input_stamp_ns` when it puts that
setpoint on the bus (`latency_us.can_to_setpoint_p50/p99` in `exo/health/bridge`).

    .venv/bin/python bench/bench_e2e.py --seconds 20 [--json out.json] [--secure | --cache-cost PAIRS]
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


def bench_e2e(seconds: float = 20.0, warmup_s: float = 5.0, live_client: bool = True,
              secure: bool = False, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The `latency` section of `exo bench --json`: the loop with no Foxglove client, then (in the same
    run, `live_client`) with one client of `exo live` subscribed to every channel and reading it.
    `secure`: `exo up --secure` (authenticated sessions and the access rules) on certificates made for
    the run. `extra`: config overrides for the whole loop (e.g. `record.cache_s`)."""
    if secure:
        import tempfile
        from pathlib import Path

        from exo.certs import DEFAULT_HOSTS, init

        with tempfile.TemporaryDirectory() as pki:
            init(Path(pki), list(DEFAULT_HOSTS), days=1)
            return _bench_e2e(seconds, warmup_s, live_client, {"security.dir": pki, **(extra or {})}, True)
    return _bench_e2e(seconds, warmup_s, live_client, extra or {}, False)


def _bench_e2e(seconds: float, warmup_s: float, live_client: bool, extra: dict[str, Any],
               secure: bool) -> dict[str, Any]:
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides: dict[str, Any] = {
        "zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint], "rates.health_hz": 2.0,
        "can.options.port": _free_port(socket.AF_INET6, socket.SOCK_DGRAM), "live.port": _free_port(), **extra,
    }
    cfg = load_config(overrides=overrides, environ={})
    cmd = [sys.executable, "-m", "exo", *_set_args(overrides), "up", "--sim", "--no-record",
           *(["--secure"] if secure else [])]
    if secure:  # this process's own session: a reader's role
        overrides |= {"security.enabled": True, "security.role": "recorder"}
    up = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    phases: dict[str, dict[str, Any]] = {}
    try:
        _wait_until_up(up, _realtime_processes(load_config(overrides=overrides)))  # the children read the environment
        with Node("bench", load_config(overrides=overrides, environ={})) as node:
            meter = _LatencyMeter(node)
            time.sleep(warmup_s)
            phases["none"] = meter.measure(seconds)
            if live_client:
                with _LiveClient(f"ws://127.0.0.1:{cfg.live.port}") as client:
                    time.sleep(2.0)  # channels advertised and subscribed; the bridge's window refilled
                    before = client.messages
                    phases["live"] = meter.measure(seconds)
                    phases["live"]["client_messages_per_s"] = round((client.messages - before) / seconds, 1)
    finally:
        up.terminate()
        up.wait(60)
    out = phases["none"] | {"seconds": seconds, "endpoint": cfg.zenoh.connect[0], "secure": secure}
    if "live" in phases:
        out["with_live_client"] = phases["live"]
    return out


class _LatencyMeter:
    """CAN frame → phase (every phase message) and → setpoint on the bus (the bridge's health)."""

    def __init__(self, node: Node) -> None:
        self.phase_us: list[float] = []
        self.bridge_health: list[Health] = []
        self.lock = threading.Lock()
        self.recording = threading.Event()
        node.subscribe(keys.ALL_GAIT_PHASES, self._on_phase)
        node.subscribe(keys.health("bridge"), lambda m, _k: self.bridge_health.append(m))

    def _on_phase(self, msg: GaitPhase, _key: str) -> None:
        if self.recording.is_set() and msg.valid and msg.input_stamp_ns:
            with self.lock:
                self.phase_us.append((msg.stamp_ns - msg.input_stamp_ns) / 1e3)

    def measure(self, seconds: float) -> dict[str, Any]:
        with self.lock:
            self.phase_us.clear()
        first_health = len(self.bridge_health)
        self.recording.set()
        time.sleep(seconds)
        self.recording.clear()
        last = self.bridge_health[-1] if len(self.bridge_health) > first_health else None
        setpoint = {"p50": float("nan"), "p99": float("nan")}
        if last is not None:
            setpoint = {"p50": last.latency_us.get("can_to_setpoint_p50", float("nan")),
                        "p99": last.latency_us.get("can_to_setpoint_p99", float("nan"))}
        with self.lock:
            return {"can_to_phase_us": _stats(list(self.phase_us)), "can_to_setpoint_us": setpoint}


class _LiveClient:
    """One Foxglove WebSocket client (`websockets`, the dev extra) subscribed to every channel `exo live`
    advertises, reading everything on a thread of its own (what an open Foxglove app does)."""

    def __init__(self, url: str) -> None:
        import json

        from websockets.sync.client import connect
        from websockets.typing import Subprotocol

        self._json = json
        protocols = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]  # see tests/helpers
        self.ws = connect(url, subprotocols=protocols, max_size=None, legacy=True)
        self.messages = 0
        self._subscribed: set[int] = set()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes):
                    self.messages += 1
                    continue
                msg = self._json.loads(frame)
                if msg.get("op") == "advertise":
                    new = [c["id"] for c in msg["channels"] if c["id"] not in self._subscribed]
                    self._subscribed.update(new)
                    self.ws.send(self._json.dumps({"op": "subscribe",
                                                   "subscriptions": [{"id": c, "channelId": c} for c in new]}))
        except Exception:  # the server went away: the measurement is over
            return

    def __enter__(self) -> _LiveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.ws.close()


def bench_cache_cost(seconds: float = 20.0, pairs: int = 2) -> dict[str, Any]:
    """The loop's latency with the recording caches (`record.cache_s`, advanced publishers) against
    plain publishers (`record.cache_s = 0`), no recorder listening, in alternating runs; p99 ratio."""
    runs: dict[str, list[dict[str, Any]]] = {"cached": [], "plain": []}
    for _ in range(pairs):
        for name, cache_s in (("plain", 0.0), ("cached", 10.0)):
            runs[name].append(bench_e2e(seconds, live_client=False, extra={"record.cache_s": cache_s}))
    out: dict[str, Any] = {"seconds": seconds, "pairs": pairs}
    for metric in ("can_to_phase_us", "can_to_setpoint_us"):
        per = {name: [r.get(metric, {}).get("p99", float("nan")) for r in rs] for name, rs in runs.items()}
        out[metric] = {"p99_cached": per["cached"], "p99_plain": per["plain"],
                       "p99_ratio_median": float(np.nanmedian(per["cached"]) / np.nanmedian(per["plain"]))}
    return out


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
    parser.add_argument("--secure", action="store_true", help="also the loop with security on, after it")
    parser.add_argument("--cache-cost", type=int, metavar="PAIRS",
                        help="instead: PAIRS alternating runs with plain and with cached publishers")
    args = parser.parse_args()
    if args.cache_cost:
        print_and_save({"cache_cost": bench_cache_cost(args.seconds, args.cache_cost)}, args.json)
        return 0
    out = {"latency": bench_e2e(args.seconds)}
    if args.secure:
        out["latency_secure"] = bench_e2e(args.seconds, live_client=False, secure=True)
    print_and_save(out, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
