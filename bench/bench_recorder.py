"""Recorder throughput: real publisher processes flood a real router while `exo record` writes to disk.

    .venv/bin/python bench/bench_recorder.py --seconds 10 [--rate 25000] [--publishers 1] [--qos block]
    .venv/bin/python bench/bench_recorder.py --offline --seconds 60

`msgs_per_s` is messages in the finished file divided by the span of their receive times;
`drops` is everything published but not in the file (queue overflow, write loss or transport),
so 0 means nothing was lost anywhere. `bench_recorder()` returns the same dict for `exo bench`.

`--offline` times `exo replay --offline` on a synthetic walk of `--seconds` (joint states at
`rates.sim_joint_hz` on six joints): each service's real core where its module and model load,
otherwise a stand-in that consumes the same inputs and produces outputs at the real rates (with
stand-ins only, the number is the framework's own cost: reading, decoding, the event loop,
validation and writing). The result says which cores were real.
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


class _StandIn:
    """Consumes a service's inputs and emits outputs at its real rate (no model)."""

    def __init__(self, name: str, inputs: tuple[str, ...], tick_hz: float | None) -> None:
        self.name, self.inputs, self.tick_hz = name, inputs, tick_hz
        self.positions: dict[tuple[str, str], float] = {}

    def handle(self, key: str, msg: Any, t_ns: int) -> list[tuple[str, dict]]:
        if self.name != "phase" or not key.endswith("/state"):
            return []
        self.positions[(msg.leg, msg.joint)] = msg.position_rad
        if msg.joint != "knee_flexion":
            return []
        return [(keys.gait_phase(msg.leg), {"leg": msg.leg, "phase": (t_ns / 1.1e9) % 1.0, "uncertainty": 0.05,
                                            "valid": True})]

    def tick(self, t_ns: int) -> list[tuple[str, dict]]:
        if self.name == "period":
            return [(keys.GAIT_PERIOD, {"period_s": 1.1, "std_s": 0.05, "prior_s": 1.1, "prior_std_s": 0.1,
                                        "speed_m_s": 1.0})]
        if self.name == "trajectory":
            return [(keys.joint_setpoint(leg, joint), {"leg": leg, "joint": joint, "position_rad": 0.1,
                                                       "velocity_rad_s": 0.0, "mode": "track"})
                    for leg, joint in keys.ALL_JOINTS]
        return []

    def health(self) -> dict[str, Any]:
        return {}


# A walk in sines (1.1 s cycles, the legs half a cycle apart, inside every joint's limits): the offline
# benchmark's recording and the tests' synthetic walks.
SINE_GAIT_PERIOD_S = 1.1
SINE_GAIT = {"hip_flexion": (0.2, 0.35), "hip_abduction": (0.0, 0.05), "knee_flexion": (0.6, 0.5)}  # mean, amplitude


def sine_gait(leg: str, joint: str, t_s: float) -> tuple[float, float]:
    """(position rad, velocity rad/s) of `leg`'s `joint` at `t_s`."""
    cycle = (t_s / SINE_GAIT_PERIOD_S + (0.5 if leg == "right" else 0.0)) % 1.0
    mean, amp = SINE_GAIT[joint]
    w = 2 * math.pi / SINE_GAIT_PERIOD_S
    return mean + amp * math.sin(2 * math.pi * cycle), amp * w * math.cos(2 * math.pi * cycle)


def _synthetic_walk(path: Path, cfg: Any, seconds: float) -> int:
    from recorder.writer import RecordingWriter
    from shared.messages import PilotProfile, WalkCommand

    # What a live recording holds: joint states at the rate the bridge forwards them.
    hz = cfg.bridge.state_publish_hz or cfg.rates.sim_joint_hz
    mono0 = now_ns()
    offset = time.time_ns() - mono0
    writer = RecordingWriter(path, cfg.record, {}, [], clock=lambda: (mono0 + offset, mono0))
    writer.open_next()
    writer.write(mono0 + offset, keys.PILOT_PROFILE, encode(PilotProfile(
        stamp_ns=mono0, source="cli", seq=0, age_years=30, sex="F", height_m=1.7, mass_kg=65)))
    writer.write(mono0 + offset, keys.PILOT_COMMAND, encode(WalkCommand(
        stamp_ns=mono0, source="cli", seq=0, mode="walk", speed_m_s=1.0)))
    n = 0
    for i in range(int(seconds * hz)):
        stamp = mono0 + 1_000_000 + int(i * 1e9 / hz)
        for leg, joint in keys.ALL_JOINTS:
            pos, vel = sine_gait(leg, joint, i / hz)
            state = JointState(stamp_ns=stamp, source="bridge", seq=i, leg=leg, joint=joint, position_rad=pos,
                               velocity_rad_s=vel)
            writer.write(stamp + 500_000 + offset, keys.joint_state(leg, joint), encode(state))
            n += 1
    writer.close()
    return n


def bench_offline(seconds: float = 60.0) -> dict[str, Any]:
    """Wall time of the offline re-run of a `seconds`-long recording."""
    from exo.offline import rerun
    from shared import processes

    cfg = load_config(environ={})
    models = cfg.resolve(cfg.models.dir)
    stand_ins = {
        "phase": _StandIn("phase", (keys.ALL_JOINT_STATES, keys.GAIT_PERIOD), 20.0),
        "period": _StandIn("period", (keys.ALL_GAIT_PHASES, keys.PILOT_PROFILE, keys.PILOT_COMMAND), 1.0),
        "trajectory": _StandIn("trajectory", (keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.GAIT_PERIOD,
                                              keys.ALL_GAIT_PHASES, keys.ALL_JOINT_STATES), cfg.rates.control_hz),
    }
    cores, kinds = [], {}
    for process in processes.model_services():
        service = process.name
        try:
            cores.append(process.core_class()(cfg, models))
            kinds[service] = "real"
        except (ImportError, RuntimeError) as exc:  # absent module or model
            cores.append(stand_ins[service])
            kinds[service] = f"stand-in ({str(exc)[:80]})"
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "walk.mcap"
        n = _synthetic_walk(source, cfg, seconds)
        result = rerun(cfg, [source], models, Path(tmp) / "rerun.mcap", cores=cores, progress=False)
    return {"recorded_s": result.recorded_s, "wall_s": result.wall_s, "inputs": n, "outputs": result.outputs,
            "realtime_factor": result.recorded_s / result.wall_s, "cores": kinds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="how long the publishers send")
    parser.add_argument("--rate", type=float, default=25_000.0, help="total messages per second offered")
    parser.add_argument("--publishers", type=int, default=1, help="publisher processes")
    parser.add_argument("--qos", choices=["block", "control"], default="block",
                        help="block: batched, back-pressured publishers; control: the system's express/DROP ones")
    parser.add_argument("--offline", action="store_true", help="time the offline re-run instead")
    parser.add_argument("--publish", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        endpoint, name, seconds, rate, qos = args.publish
        print(json.dumps(publish(endpoint, name, float(seconds), float(rate), qos)))
        return 0
    if args.offline:
        print(json.dumps(bench_offline(args.seconds), indent=2))
        return 0
    print(json.dumps(bench_recorder(args.seconds, args.rate, args.publishers, args.qos), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
