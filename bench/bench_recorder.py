"""Recorder throughput: real publisher processes flood a real router while `exo record` writes to disk.

    .venv/bin/python bench/bench_recorder.py --seconds 10 [--rate 25000] [--publishers 2]

`msgs_per_s` is messages in the finished file divided by the span of their receive times;
`drops` is everything published but not in the file (queue overflow, write loss or transport),
so 0 means nothing was lost anywhere. `bench_recorder()` returns the same dict for `exo bench`.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from shared import keys
from shared.config import dump_toml_value, load_config
from shared.messages import Health, JointState, encode, now_ns
from shared.node import Node

BATCH_S = 0.002  # publishers send in small bursts at this interval to hold the rate


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publish(endpoint: str, name: str, seconds: float, rate_hz: float, qos: str = "block") -> dict[str, Any]:
    """Publish joint states round-robin on the six joints at `rate_hz` for `seconds`.

    qos "block": batched, congestion control BLOCK (what the recorder absorbs, nothing lost in
    transport); "control": the system's own publishers (express, DROP: transport may shed load).
    """
    import zenoh

    cfg = load_config(overrides={"zenoh.connect": [endpoint]}, environ={})
    with Node(name, cfg) as node:
        pubs = []
        for leg, joint in keys.ALL_JOINTS:
            key = keys.joint_state(leg, joint)
            zpub = (node.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                   express=False) if qos == "block" else None)
            pubs.append((key, zpub, leg, joint))
        time.sleep(0.5)  # routes settle before the clock starts
        sent, start = 0, time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds:
            due = int(elapsed * rate_hz)
            while sent < due:
                key, zpub, leg, joint = pubs[sent % len(pubs)]
                fields = {"leg": leg, "joint": joint, "position_rad": math.sin(sent * 1e-3), "velocity_rad_s": 0.1}
                if zpub is None:
                    node.publisher(key).put(**fields)
                else:
                    zpub.put(encode(JointState(stamp_ns=now_ns(), source=name, seq=sent // len(pubs), **fields)))
                sent += 1
            time.sleep(BATCH_S)
        return {"sent": sent, "seconds": time.monotonic() - start}


def bench_recorder(seconds: float = 10.0, rate_hz: float = 25_000.0, publishers: int = 1, qos: str = "block",
                   out_dir: Path | None = None) -> dict[str, Any]:
    from recorder.reader import scan

    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    overrides = {"zenoh.router_listen": [endpoint], "zenoh.connect": [endpoint]}
    cfg = load_config(overrides=overrides, environ={})
    tmp = tempfile.TemporaryDirectory() if out_dir is None else None
    out = Path(out_dir or tmp.name) / "bench.mcap"  # type: ignore[union-attr]
    set_args = [a for k, v in overrides.items() for a in ("--set", f"{k}={dump_toml_value(v)}")]
    final_health: list[Health] = []
    with Node("router", cfg, mode="router") as router:
        alive = threading.Event()
        router.session.liveliness().declare_subscriber(
            keys.alive("recorder"), lambda _s: alive.set(), history=True)
        router.subscribe(keys.health("recorder"), lambda m, _k: final_health.append(m))
        recorder = subprocess.Popen([sys.executable, "-m", "exo", *set_args, "record", "--out", str(out)])
        if not alive.wait(30):
            recorder.kill()
            raise RuntimeError("recorder did not start")
        pubs = [subprocess.Popen([sys.executable, __file__, "--publish", endpoint, f"bench{i}", str(seconds),
                                  str(rate_hz / publishers), qos], stdout=subprocess.PIPE, text=True)
                for i in range(publishers)]
        results = [json.loads(p.communicate(timeout=seconds + 60)[0]) for p in pubs]
        time.sleep(0.5)
        recorder.send_signal(signal.SIGTERM)
        recorder.wait(60)
    counters = final_health[-1].counters if final_health else {}
    recorded, first, last = 0, None, None
    for channel, message in scan(out):
        if channel.topic.startswith("exo/joint/"):
            recorded += 1
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
    sent = sum(r["sent"] for r in results)
    span_s = (last - first) / 1e9 if recorded > 1 else float("nan")
    size = out.stat().st_size
    if tmp is not None:
        tmp.cleanup()
    return {
        "msgs_per_s": recorded / span_s if recorded > 1 else 0.0,
        "drops": sent - recorded,
        "sent": sent,
        "recorded": recorded,
        "publish_rate_hz": sent / max(r["seconds"] for r in results),
        "recorder_queue_drops": counters.get("drops", 0),
        "recorder_lost": counters.get("lost", 0),
        "file_mb": size / 1e6,
        "seconds": seconds,
        "qos": qos,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="how long the publishers send")
    parser.add_argument("--rate", type=float, default=25_000.0, help="total messages per second offered")
    parser.add_argument("--publishers", type=int, default=1, help="publisher processes")
    parser.add_argument("--qos", choices=["block", "control"], default="block",
                        help="block: batched, back-pressured publishers; control: the system's express/DROP ones")
    parser.add_argument("--publish", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        endpoint, name, seconds, rate, qos = args.publish
        print(json.dumps(publish(endpoint, name, float(seconds), float(rate), qos)))
        return 0
    print(json.dumps(bench_recorder(args.seconds, args.rate, args.publishers, args.qos), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
