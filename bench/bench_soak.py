"""Soak: the whole simulated loop with recording for MINUTES, the recorder watched throughout.

    .venv/bin/exo bench --soak 30 --json out/soak.json        # also writes out/soak.png
    .venv/bin/python bench/bench_soak.py --minutes 2 --json out/soak.json [--no-busy-core]

By default a second process keeps one core busy the whole time (the condition the recorder must
hold under). Reported: the recorder's drops (per key, and of the never-thinned keys), sequence gaps,
malformed payloads (re-checked from the file, every payload decoded against its key's type), queue
high-water marks, the recorder's RSS every 10 s, end-to-end latency per minute (the bridge's
CAN→setpoint p50/p99, from the services' own stamps) and the recording's size. Not part of
`make test`: it runs for as long as it is asked to.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.bench_bridge import _free_port, _set_args
from bench.bench_e2e import _realtime_processes, _wait_until_up
from bench.env import environment, print_and_save
from recorder.queue import is_kept
from shared import keys
from shared.config import load_config
from shared.messages import Health, PayloadError, decode, message_type
from shared.node import Node

RSS_EVERY_S = 10.0


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, ValueError, IndexError):
                continue
    return out


def _recorder_pid(up_pid: int) -> int | None:
    for pid in _children(up_pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue
        if b"record" in argv:
            return pid
    return None


def _rss_mb(pid: int | None) -> float | None:
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def check_file(paths: list[Path]) -> dict[str, Any]:
    """Independent of the recorder's own counters: every payload decoded against its key's type."""
    from recorder.reader import scan

    messages, malformed, by_key = 0, 0, {}
    for path in paths:
        for channel, message in scan(path):
            messages += 1
            by_key[channel.topic] = by_key.get(channel.topic, 0) + 1
            cls = message_type(channel.topic)
            if cls is None:
                continue
            try:
                decode(cls, message.data)
            except PayloadError:
                malformed += 1
    return {"messages": messages, "malformed": malformed, "keys": len(by_key)}


def bench_soak(minutes: float, busy_core: bool = True, out_dir: Path | None = None) -> dict[str, Any]:
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides: dict[str, Any] = {"zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint],
                                 "rates.health_hz": 1.0,
                                 "can.options.port": _free_port(socket.AF_INET6, socket.SOCK_DGRAM),
                                 "live.port": _free_port()}
    work = Path(out_dir or tempfile.mkdtemp(prefix="exo-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    record = work / "soak.mcap"
    for old in work.glob("soak*.mcap"):
        old.unlink()
    cmd = [sys.executable, "-m", "exo", *_set_args(overrides), "up", "--sim", "--record", str(record)]
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy_core else None
    up = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    recorder: list[Health] = []
    bridge: list[tuple[float, Health]] = []
    rss: list[tuple[float, float]] = []
    try:
        _wait_until_up(up, _realtime_processes(load_config(overrides=overrides)))
        rec_pid = _recorder_pid(up.pid)
        with Node("soak", load_config(overrides=overrides, environ={})) as node:
            t0 = time.monotonic()
            node.subscribe(keys.health("recorder"), lambda m, _k: recorder.append(m))
            node.subscribe(keys.health("bridge"), lambda m, _k: bridge.append((time.monotonic() - t0, m)))
            next_rss, end = t0, t0 + minutes * 60.0
            while time.monotonic() < end and up.poll() is None:
                now = time.monotonic()
                if now >= next_rss:
                    value = _rss_mb(rec_pid) or _rss_mb(rec_pid := _recorder_pid(up.pid))
                    if value is not None:
                        rss.append((now - t0, value))
                    print(f"soak: {(now - t0) / 60:5.1f} min, recorder RSS {value} MB,"
                          f" queued {recorder[-1].counters.get('queued') if recorder else '?'}", flush=True)
                    next_rss = now + RSS_EVERY_S
                time.sleep(0.5)
            _stop(up)  # still subscribed: the recorder's final health (after its last write) arrives
    finally:
        _stop(up)
        if busy is not None:
            busy.kill()
    return _summary(minutes, busy_core, recorder, bridge, rss, sorted(work.glob("soak*.mcap")), work)


def _stop(up: subprocess.Popen) -> None:
    if up.poll() is not None:
        return
    up.send_signal(signal.SIGINT)
    try:
        up.wait(120)
    except subprocess.TimeoutExpired:
        up.kill()


def _per_minute(bridge: list[tuple[float, Health]]) -> list[dict[str, Any]]:
    """The bridge's CAN→setpoint latency (its window of recent setpoints) sampled once a minute."""
    out, minute = [], 1
    for t, h in bridge:
        if t >= minute * 60.0:
            out.append({"minute": minute, "can_to_setpoint_p50_us": h.latency_us.get("can_to_setpoint_p50"),
                        "can_to_setpoint_p99_us": h.latency_us.get("can_to_setpoint_p99")})
            minute += 1
    return out


def _summary(minutes: float, busy_core: bool, recorder: list[Health], bridge: list[tuple[float, Health]],
             rss: list[tuple[float, float]], files: list[Path], work: Path) -> dict[str, Any]:
    final = recorder[-1].counters if recorder else {}
    drops_by_key = {k.split(":", 1)[1]: v for k, v in final.items() if k.startswith("drops:")}
    rss_at_2 = next((v for t, v in rss if t >= 120.0), None)
    rss_max_after_2 = max((v for t, v in rss if t >= 120.0), default=None)
    result = {
        "minutes": minutes, "busy_core": busy_core,
        "recorder": {k: final.get(k) for k in ("written", "drops", "lost", "gaps", "malformed", "queue_high_water",
                                               "queue_high_water_bytes", "bytes", "files")},
        "drops_by_key": drops_by_key,
        "drops_of_kept_keys": sum(v for k, v in drops_by_key.items() if is_kept(k)),
        "file": check_file(files) | {"bytes": sum(p.stat().st_size for p in files), "files": [str(p) for p in files]},
        "rss_mb": {"at_2_min": rss_at_2, "max_after_2_min": rss_max_after_2,
                   "growth_after_2_min": (rss_max_after_2 / rss_at_2 - 1.0) if rss_at_2 and rss_max_after_2 else None,
                   "samples": [[round(t, 1), round(v, 1)] for t, v in rss]},
        "latency_per_minute": _per_minute(bridge),
        "env": environment(),
    }
    result["plot"] = str(_plot(result, work / "soak.png"))
    return result


def _plot(result: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rss, ax_lat) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    samples = result["rss_mb"]["samples"]
    ax_rss.plot([t / 60 for t, _ in samples], [v for _, v in samples], color="tab:blue")
    ax_rss.set_ylabel("recorder RSS (MB)")
    ax_rss.set_ylim(bottom=0)
    ax_rss.set_title(f"soak {result['minutes']:g} min, busy core: {result['busy_core']}; drops "
                     f"{result['recorder']['drops']}, malformed in file {result['file']['malformed']}")
    lat = result["latency_per_minute"]
    for field, style in (("can_to_setpoint_p50_us", "-"), ("can_to_setpoint_p99_us", "--")):
        ax_lat.plot([x["minute"] for x in lat], [(x[field] or float("nan")) / 1e3 for x in lat], style,
                    label=field.replace("_us", "").replace("_", " "))
    ax_lat.set_xlabel("time (min)")
    ax_lat.set_ylabel("CAN → setpoint (ms)")
    ax_lat.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--no-busy-core", action="store_true")
    args = parser.parse_args()
    result = bench_soak(args.minutes, not args.no_busy_core, args.json.parent / (args.json.stem + "-files"))
    print_and_save({"soak": result}, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
