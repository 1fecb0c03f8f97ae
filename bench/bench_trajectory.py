"""Trajectory generation cost on one core: the 6-joint update and the 200 Hz tick.

    taskset -c 0 .venv/bin/python bench/bench_trajectory.py [--models DIR] [--repeats 300]

`update_6_joints`: what the service does when a trajectory must change, for all six joints (key-point
network, anchor conditioning, safety filter, spline build) — issue 4 target <= 2 ms. `tick`: one 200 Hz tick
of a walking TrajectoryCore (six spline evaluations and clamps). Single-threaded numpy (BLAS threads
pinned to 1). The machine's load average is reported with the numbers: on a shared CPU they vary.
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
from services.trajectory.core import Cycle, TrajectoryCore  # noqa: E402
from services.trajectory.model import make_inputs  # noqa: E402
from shared import keys  # noqa: E402
from shared.config import load_config  # noqa: E402
from shared.keys import ALL_JOINTS, JOINTS, LEGS  # noqa: E402
from shared.messages import GaitPeriod, GaitPhase, JointState, WalkCommand  # noqa: E402


def _stats(samples_s: list[float]) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {"mean_us": float(us.mean()), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}


def bench_trajectory(model_dir: Path | None = None, repeats: int = 300) -> dict:
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rng = np.random.default_rng(0)
    update = []
    for _ in range(repeats):
        speed, phase = float(rng.uniform(0.3, 1.6)), float(rng.uniform(0, 1))
        t0 = time.perf_counter()
        for _leg in LEGS:
            for joint in JOINTS:
                x = make_inputs(30.0, "F", 1.70, 62.0, speed, phase, 0.3 if joint != "hip_abduction" else 0.0)
                Cycle(core.model.generate(joint, x, 1.2).keypoints, 1.2)
        update.append(time.perf_counter() - t0)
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
    return {"update_6_joints": _stats(update), "tick": _stats(ticks), "target_update_us": 2000,
            "repeats": repeats, "loadavg_1min": os.getloadavg()[0], "env": environment()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=Path, default=None)
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args()
    print(json.dumps(bench_trajectory(args.models, args.repeats), indent=2))


if __name__ == "__main__":
    main()
