"""Trajectory generation cost on one core: the 6-joint update and the 200 Hz tick.

    taskset -c 0 .venv/bin/python bench/bench_trajectory.py [--models DIR] [--repeats 300]

`update_6_joints`: what the service does when a trajectory must change, for all six joints (key-point
network, anchor conditioning, safety filter, spline build) — issue 4 target <= 2 ms. Each update takes a
new random speed (a speed change: the phase-set cache of `spline` misses for the first leg), the legs half
a cycle apart as in walking, and each joint's current angle where a walking person's would be: the
population mean curve at that speed and phase plus N(0, 3°) (a person's offset), which the last cycle
has measured (`offset`: the service's steady state, conditioning on it included). `update_6_joints_cold`:
the same with the caches emptied before each leg (the worst case). `update_6_joints_fixed_angle`:
the current angle fixed at 0.3 rad (hip abduction 0) whatever the phase, as this bench did before
2026-12-13, no offset known: far from most real cycles, so about a quarter of the joints take the
slower fallback path.
`update_leg_new_cycle`: one leg's three joints at a new cycle, speed unchanged (the common case while
walking). `tick`: one 200 Hz tick of a walking TrajectoryCore (six spline evaluations and clamps).
Single-threaded numpy (BLAS threads pinned to 1). The machine's load average is reported with the
numbers: on a shared CPU they vary.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.env import environment  # noqa: E402
from services.trajectory import spline  # noqa: E402
from services.trajectory.core import Cycle, TrajectoryCore  # noqa: E402
from services.trajectory.net import make_inputs  # noqa: E402
from shared import keys  # noqa: E402
from shared.config import load_config  # noqa: E402
from shared.keys import ALL_JOINTS, JOINTS, LEGS  # noqa: E402
from shared.messages import GaitPeriod, GaitPhase, JointState, WalkCommand  # noqa: E402
from shared.node import freeze_startup_objects  # noqa: E402


def _stats(samples_s: list[float]) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {"mean_us": float(us.mean()), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def bench_trajectory(model_dir: Path | None = None, repeats: int = 300) -> dict:
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    freeze_startup_objects()  # as the service does when it is ready (shared.node)
    rng = np.random.default_rng(0)
    counters = core.model.safety.counters

    def clear_caches() -> None:
        spline.clear_cache()
        for jm in core.model.joints.values():
            jm.net.clear_cache()

    def walking_angle(joint: str, speed: float, phase: float) -> tuple[float, float | None]:
        curve = core.model.joints[joint].population.curve(speed)
        offset = np.radians(3.0) * rng.standard_normal()
        return float(np.interp(phase, np.linspace(0, 1, len(curve)), curve)) + offset, offset

    def fixed_angle(joint: str, _speed: float, _phase: float) -> tuple[float, float | None]:
        return (0.3 if joint != "hip_abduction" else 0.0), None

    def generate_leg(speed: float, phase: float, angle_of=walking_angle, cold: bool = False) -> float:
        if cold:
            clear_caches()
        angles = {joint: angle_of(joint, speed, phase) for joint in JOINTS}  # not timed: the bridge's input
        t0 = time.perf_counter()
        for joint in JOINTS:
            angle, offset = angles[joint]
            x = make_inputs(30.0, "F", 1.70, 62.0, speed, phase, angle)
            Cycle(core.model.generate(joint, x, 1.2, offset).keypoints, 1.2)
        return time.perf_counter() - t0

    samples: dict[str, list[float]] = {"update_6_joints": [], "update_6_joints_cold": [],
                                       "update_6_joints_fixed_angle": [], "update_leg_new_cycle": []}
    fallbacks: dict[str, int] = {}
    for _ in range(repeats):
        speed, phase = float(rng.uniform(0.3, 1.6)), float(rng.uniform(0, 1))
        for name in ("update_6_joints", "update_6_joints_cold", "update_6_joints_fixed_angle"):
            if name != "update_6_joints":  # that one follows another speed's update: its first leg misses
                clear_caches()
            before = counters["fallback"]
            angle_of = fixed_angle if name.endswith("fixed_angle") else walking_angle
            cold = name.endswith("cold")
            samples[name].append(sum(generate_leg(speed, (phase + off) % 1.0, angle_of, cold)
                                     for off in (0.0, 0.5)))  # left, right: half a cycle apart
            fallbacks[name] = fallbacks.get(name, 0) + counters["fallback"] - before
        samples["update_leg_new_cycle"].append(generate_leg(speed, float(rng.uniform(0.0, 0.05))))
    t = 1_000_000_000
    h = {"stamp_ns": t, "source": "bench", "seq": 0}
    core.handle(keys.GAIT_PERIOD, GaitPeriod(**h, period_s=1.2, std_s=0.0, prior_s=1.2, prior_std_s=0.0,
                                             speed_m_s=0.8), t)
    core.handle(keys.PILOT_COMMAND, WalkCommand(**h, mode="walk", speed_m_s=0.8), t)
    for leg, joint in ALL_JOINTS:
        core.handle(keys.joint_state(leg, joint), JointState(**h, leg=leg, joint=joint, position_rad=0.2,
                                                             velocity_rad_s=0.0), t)
    for leg in LEGS:
        core.handle(keys.gait_phase(leg), GaitPhase(**h, leg=leg, phase=0.1, uncertainty=0.0, valid=True), t)
    ticks = []
    for i in range(repeats * 10):
        now = t + (i + 1) * 5_000_000  # one control period per step
        for leg, joint in ALL_JOINTS:  # fresh states, as the bridge forwards them
            core.handle(keys.joint_state(leg, joint), JointState(**{**h, "stamp_ns": now}, leg=leg, joint=joint,
                                                                 position_rad=0.2, velocity_rad_s=0.0), now)
        t0 = time.perf_counter()
        out = []
        for leg in LEGS:  # the phase sample that meets the control deadline emits the leg's setpoints
            phase = (0.1 + (i + 1) * 0.005 / 1.2) % 1.0
            out += core.handle(keys.gait_phase(leg), GaitPhase(**{**h, "stamp_ns": now}, leg=leg, phase=phase,
                                                               uncertainty=0.0, valid=True), now)
        ticks.append(time.perf_counter() - t0)
    assert sum(k.endswith("/setpoint") for k, _f in out) == 6
    return {**{name: _stats(v) for name, v in samples.items()},
            "fallback_share": {name: n / (6 * repeats) for name, n in fallbacks.items()},
            "tick": _stats(ticks), "target_update_us": 2000,
            "repeats": repeats, "loadavg_1min": os.getloadavg()[0], "env": environment()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=None)
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args()
    print(json.dumps(bench_trajectory(args.models, args.repeats), indent=2))


if __name__ == "__main__":
    main()
