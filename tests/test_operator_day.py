"""The operator's day under `exo up --sim` (issue 22): commands stick, a profile change reaches the
loop, an e-stop latches and holds until `stand`, nothing resumes walking without a walk command,
`exo status` tells each state by its exit code, and the recording shows it all."""

from __future__ import annotations

import itertools
import json
import math
import signal
import subprocess
import time

import pytest
from conftest import SCHREIBER, exo_cmd, needs_data, run_exo, set_args, wait_for
from helpers.can_rig import free_udp_port
from helpers.continuity import jumps, stall_near, stalls
from helpers.stderr_log import StderrLog

from recorder.reader import read_all
from shared import keys
from shared.config import load_config
from shared.node import Node
from shared.pose import standing_rad

pytestmark = pytest.mark.slow


def _status(argv) -> tuple[int, dict]:
    done = run_exo(*argv, "status", "--window", "0.5", "--json", timeout=60)
    return done.returncode, json.loads(done.stdout)


@needs_data(SCHREIBER)
def test_commands_stick_estop_latches_and_nothing_walks_without_a_walk_command(overrides, tmp_path):
    overrides = {**overrides, "can.options.port": free_udp_port(), "rates.health_hz": 4.0}
    argv = set_args(overrides)
    out = tmp_path / "day.mcap"
    up = subprocess.Popen(exo_cmd(*argv, "up", "--sim", "--record", str(out)), stderr=subprocess.PIPE, text=True)
    log = StderrLog(up)
    cfg = load_config(overrides=overrides, environ={})

    def pilot(*args: str) -> None:
        done = run_exo(*argv, "pilot", *args, timeout=60)
        assert done.returncode == 0, done.stderr[-1000:]

    try:
        assert wait_for(lambda: "all processes alive" in log.text, 180), log.text[-3000:]
        with Node("observer", cfg):
            # The simulator announced its subject once: the loop walks; then the operator takes over.
            assert wait_for(lambda: _status(argv)[0] == 0, 60), "the loop never came up ok"
            pilot("command", "--mode", "walk", "--speed", "0.4")
            time.sleep(4.0)  # two of the old 2 s re-announcements would have replaced it by now
            code, st = _status(argv)
            assert code == 0 and st["command"]["mode"] == "walk" and st["command"]["speed_m_s"] == 0.4
            assert st["command"]["source"] == "pilot", "the simulator must not take the command back"
            pilot("command", "--mode", "stand")
            pilot("profile", "--age", "30", "--sex", "F", "--height", "1.70", "--mass", "62")
            pilot("command", "--mode", "estop")
            assert wait_for(lambda: _status(argv)[1]["estop_latched"] is True, 20)
            code, st = _status(argv)
            assert code == 1 and "bridge" in st["in_fault"] and st["faults"][0]["code"] == "estop"
            # Issue 33: a walk while latched is refused in one line, nothing is sent, nothing tracks.
            refused = run_exo(*argv, "pilot", "command", "--mode", "walk", "--speed", "0.8", timeout=60)
            assert refused.returncode == 1, refused.stderr[-1000:]
            lines = refused.stderr.strip().splitlines()
            assert "walk refused: the e-stop is latched" in lines[-1] and "--mode stand" in lines[-1], lines
            time.sleep(2.0)
            pilot("command", "--mode", "stand")
            assert wait_for(lambda: (lambda r: r[0] == 0 and r[1]["estop_latched"] is False)(_status(argv)), 20)
            time.sleep(6.0)  # to standing from the release (at most 6 s from rest); no walk command: no walking
            code, st = _status(argv)
            assert code == 0 and st["command"]["mode"] == "stand"
            pilot("command", "--mode", "walk", "--speed", "1.2")
            time.sleep(5.0)
            code, st = _status(argv)
            assert code == 0 and st["command"]["speed_m_s"] == 1.2
    finally:
        t_stop = time.time_ns()
        up.send_signal(signal.SIGINT)
        up.wait(120)
    assert up.returncode == 0, log.text[-3000:]

    messages, _ = read_all(out)
    recorded = [(m.log_time_ns, json.loads(m.data)) for m in messages if m.key == keys.PILOT_COMMAND]
    modes = [(c["mode"], c["speed_m_s"], c["source"]) for _t, c in recorded]
    sim_walks = [m for m in modes if m[2] == "sim"]
    assert len(sim_walks) == 1, f"the simulator announces once: {modes}"
    assert [m[:2] for m in modes if m[2] == "pilot"] == [("walk", 0.4), ("stand", 0.6), ("estop", 0.6),
                                                           ("stand", 0.6), ("walk", 1.2)]
    profiles = [json.loads(m.data) for m in messages if m.key == keys.PILOT_PROFILE]
    assert profiles[-1]["sex"] == "F" and profiles[-1]["source"] == "pilot"
    # Between the release (stand) and the last walk command the joints go to standing and stay there
    # (issue 33): each joint's setpoints run one way (the standing path), ending at the upright pose;
    # a walk would swing them back and forth.
    t_release, t_walk = recorded[-2][0], recorded[-1][0]
    for leg, joint in keys.ALL_JOINTS:
        sent = [json.loads(m.data) for m in messages
                if m.key == keys.joint_setpoint(leg, joint) and t_release < m.log_time_ns < t_walk]
        path = [s["position_rad"] for s in sent if s["mode"] == "track"]
        steps = [b - a for a, b in itertools.pairwise(path)]
        assert all(d <= 1e-4 for d in steps) or all(d >= -1e-4 for d in steps), \
            (f"{leg} {joint}: the setpoints after the release turn back (walking?)",
             [(s["mode"], round(math.degrees(s["position_rad"]), 2)) for s in sent][::10])
        upright = pytest.approx(standing_rad(joint), abs=math.radians(0.5))
        assert sent and sent[-1]["position_rad"] == upright, (leg, joint, sent[-1])
    # The release starts where the drives were held: no setpoint more than 0.5 deg from the joint's
    # position at the release within its first 200 ms (the release once latched a pose 15 deg away).
    t_estop = recorded[-3][0]
    latched = [m for m in messages if m.key.endswith("/setpoint") and t_estop + 0.2e9 < m.log_time_ns < t_release]
    assert not latched, f"{len(latched)} setpoints while the e-stop was latched"
    for leg, joint in keys.ALL_JOINTS:
        held = [json.loads(m.data)["position_rad"] for m in messages
                if m.key == keys.joint_state(leg, joint) and m.log_time_ns < t_release][-1]
        first = [json.loads(m.data) for m in messages if m.key == keys.joint_setpoint(leg, joint)
                 and t_release <= m.log_time_ns < t_release + 0.2e9]
        assert first and max(abs(f["position_rad"] - held) for f in first) <= math.radians(0.5), (leg, joint, held,
                                                                                                  first[:3])
    # A clean stop: the trajectory ends every stream on a hold, the bridge holds without a timeout.
    bridge = [(m.log_time_ns, json.loads(m.data)["counters"]) for m in messages if m.key == keys.health("bridge")]
    before = [c for t, c in bridge if t < t_stop][-1]
    final = bridge[-1][1]
    assert final.get("setpoint_timeouts", 0) == before.get("setpoint_timeouts", 0), "a timeout at the clean stop"
    assert final.get("setpoint_streams_ended", 0) >= 6
    # The closed loop (the default) through every hold and release: the trajectory never jumps, the
    # bridge limits a step only where the control process stalled (a loaded machine), no cycle fell
    # back to the population mean but where a stall had held a joint off its gait just before (a CI
    # run: the bridge held the left knee on stale setpoints, then a cycle anchored 15 deg off the gait
    # fell back), and the joints really stood still.
    assert not jumps(messages, cfg), jumps(messages, cfg)[:5]
    assert final.get("step_limited", 0) == 0 or stalls(messages, cfg) > 0, final
    assert final.get("clamped", 0) == 0, final
    cycles = [json.loads(m.data) for m in messages if m.key.startswith("exo/trajectory/")]
    fell_back = [c for c in cycles if c["fallback"] and not stall_near(messages, c["stamp_ns"], before_s=1.0)]
    assert cycles and not fell_back, ("a cycle fell back to the population mean", fell_back[:2])
    resting = [abs(json.loads(m.data)["velocity_rad_s"]) for m in messages if m.key.endswith("/state")
               and t_walk - 1e9 < m.log_time_ns < t_walk]  # standing by then: the path takes at most 6 s
    assert resting and max(resting) < 0.05, f"joints moved while standing: {max(resting):.3f} rad/s"
