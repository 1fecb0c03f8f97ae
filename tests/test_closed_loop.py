"""The closed loop, `exo up --sim --sim-mode track` (issue 26): the simulated drives follow the
setpoints. From standing, a walk command starts walking on the trajectory's phase clock, the phase
service counts the cycles the controller itself produces, and stand brings every joint to rest; no
fallback cycle and no step-limited setpoint on the way."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pytest
from conftest import exo_cmd, run_exo, set_args
from helpers.can_rig import free_udp_port
from helpers.continuity import (
    jumps,
    load_explains,
    phase_interruptions,
    stall_near,
    stalls,
    unexplained_timeouts,
)
from helpers.stderr_log import StderrLog

from recorder.reader import read_all, wall_minus_monotonic_ns
from shared import keys
from shared.config import load_config

pytestmark = pytest.mark.slow

AFTER_STAND_S = 5.0
WALK_S = 12.0
REST_DEG_S = 3.0  # a joint "at rest": encoder noise, quantisation and the drive settling on a hold stay below this
# Walking: the 90th percentile of |velocity| above this. Hip abduction swings a quarter as fast as hip
# flexion (22 deg/s quiet, 82 hip flexion, 165 knee): 20 deg/s left it 10 % of margin, and a run whose
# walk a loaded machine interrupted (valid estimates 45 %) reached 17 deg/s; half its quiet figure.
WALKING_DEG_S = {"hip_abduction": 10.0, "hip_flexion": 20.0, "knee_flexion": 20.0}


def test_walk_from_standing_and_back_in_the_closed_loop(overrides, tmp_path):
    argv = set_args({**overrides, "can.options.port": free_udp_port()})
    rec = tmp_path / "closed.mcap"
    up = subprocess.Popen(exo_cmd(*argv, "up", "--sim", "--sim-mode", "track", "--no-announce", "--record", str(rec)),
                          stderr=subprocess.PIPE, text=True)
    log = StderrLog(up)
    try:
        log.wait_for("all processes alive")
        time.sleep(1.0)  # standing
        done = run_exo(*argv, "pilot", "command", "--mode", "walk", "--speed", "0.6", timeout=60)
        assert done.returncode == 0, done.stderr[-1000:]
        time.sleep(WALK_S)
        done = run_exo(*argv, "pilot", "command", "--mode", "stand", timeout=60)
        assert done.returncode == 0, done.stderr[-1000:]
        time.sleep(AFTER_STAND_S)  # a clean stop (SIGINT), not a duration: start-up time varies with load
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=90) == 0, log.text[-3000:]
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)
    check_the_walk(rec, load_config(overrides=overrides, environ={}))


def check_the_walk(rec, cfg) -> None:
    """What the recording of a walk from standing and back must show (a function: it also runs on a
    kept recording, e.g. a failed CI run's)."""
    messages, scan = read_all(rec)
    assert scan.complete
    commands = [(m.log_time_ns, json.loads(m.data)["mode"]) for m in messages if m.key == keys.PILOT_COMMAND]
    assert [c for _t, c in commands] == ["walk", "stand"], commands
    t_walk, t_stand = commands[0][0], commands[1][0]

    speeds = {}  # per joint: (log time, |velocity| deg/s)
    for m in messages:
        if m.key.startswith("exo/joint/") and m.key.endswith("/state"):
            s = json.loads(m.data)
            speeds.setdefault((s["leg"], s["joint"]), []).append((m.log_time_ns, abs(np.degrees(s["velocity_rad_s"]))))
    assert len(speeds) == 6
    for lj, series in speeds.items():
        t, v = np.array(series).T
        before, after = v[t < t_walk], v[t > t_stand + 2e9]
        during = v[(t > t_walk + 2e9) & (t < t_stand)]
        assert len(before) > 100 and len(after) > 100, f"{lj}: too few states around the commands"
        assert before.max() < REST_DEG_S, f"{lj} moved before the walk command: {before.max():.1f} deg/s"
        assert after.max() < REST_DEG_S, f"{lj} still moving 2 s after stand: {after.max():.1f} deg/s"
        assert np.percentile(during, 90) > WALKING_DEG_S[lj[1]], f"{lj} did not walk"

    interrupted = 0
    for leg in keys.LEGS:
        phases = [json.loads(m.data) for m in messages if m.key == keys.gait_phase(leg)
                  and t_walk < m.log_time_ns < t_stand]
        cycles = max(p["cycle"] for p in phases) - phases[0]["cycle"]
        # Where the machine held the joints (a late or timed-out setpoint that a recorded stall explains),
        # the still leg was standing to the phase estimator: each such interruption costs up to two
        # cycles of the count and the share of valid estimates; so does a stall of a process just before
        # (the phase service's tick saying "no knee for 50 ms"); one the recording does not explain fails.
        breaks = phase_interruptions(messages, leg, t_walk, t_stand)
        unexplained = [t for t in breaks if not (load_explains(messages, t) or stall_near(messages, t))]
        assert not unexplained, f"{leg}: the phase was lost while walking, no load explains it: {unexplained}"
        interrupted += len(breaks)
        # ~7.4 cycles walked in 12 s at 0.6 m/s; the offset-invariant phase model (issue 16) locks only
        # after one full period of walking, and its first heel strike ends that cycle (docs/phase.md).
        assert cycles >= 6 - 2 * len(breaks), f"{leg}: {cycles} gait cycles counted while walking ({breaks})"
        walked = [m for m in messages if m.key == keys.trajectory(leg, "knee_flexion")
                  and t_walk < m.log_time_ns < t_stand]
        assert len(walked) >= 6 - 2 * len(breaks), f"{leg}: {len(walked)} cycles generated while walking"
        valid = np.mean([p["valid"] for p in phases[len(phases) // 3:]])
        assert valid > 0.95 or breaks, f"{leg}: the estimate was valid {valid:.0%} of the walk's last two thirds"

    cycles = [json.loads(m.data) for m in messages if m.key.startswith("exo/trajectory/")]
    # A fallback only where a stall had just held a joint off its gait (a process reported one within the
    # second before: the bridge's hold, or the trajectory's own on stale phases; test_operator_day).
    excused = [c for c in cycles if c["fallback"] and stall_near(messages, c["stamp_ns"], before_s=1.0)]
    fell_back = [c for c in cycles if c["fallback"] and c not in excused]
    assert len(cycles) >= 6 * (6 - interrupted) and not fell_back, ("a cycle fell back to the mean", fell_back[:2])
    faults = [json.loads(m.data) for m in messages if m.key == keys.FAULT]
    codes = {f["code"] for f in faults if f["active"]}
    assert "setpoint_clamped" not in codes, codes
    # A timeout only where the machine stalled (a process reported it, or the stream paused).
    unexplained = unexplained_timeouts(messages, cfg, wall_minus_monotonic_ns(scan))
    assert not unexplained, unexplained[:3]
    bridge = [json.loads(m.data) for m in messages if m.key == keys.health("bridge")][-1]["counters"]
    # The trajectory never jumps; the bridge limits a step only where the control process stalled.
    found = jumps(messages, cfg)
    assert not found, found[:5]
    assert bridge.get("step_limited", 0) == 0 or stalls(messages, cfg) > 0, bridge
    assert bridge.get("clamped", 0) == 0, bridge
    trajectory = [json.loads(m.data) for m in messages if m.key == keys.health("trajectory")][-1]["counters"]
    assert trajectory.get("fallbacks", 0) <= len(excused), trajectory
    assert trajectory.get("hold:unlocked", 0) == 0 or interrupted, trajectory
