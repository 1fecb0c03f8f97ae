"""The whole control loop as users run it: `exo up --sim --duration 20 --record run.mcap`, real
processes, then the recording read back (issue 7's end-to-end checks)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import time

import can
import numpy as np
import pytest
from conftest import SCHREIBER, exo_cmd, set_args
from helpers.stderr_log import StderrLog

from bridge_can import protocol
from recorder.reader import read_all
from shared import keys
from shared.config import load_config

pytestmark = pytest.mark.slow

PHASE_GAP_PP = 1.0  # online vs offline phase error, percentage points: issue 7's bound
# `exo replay --offline` of the shipped models on their own recording (issue 25), scored where both
# sides are valid (phase) / tracking (setpoints), outside the cycle after a recorded stall (excused:
# which input the stalled live service took first is not recorded). Measured on a 20 s run: phase
# 1e-4 cycles, setpoints 0.001-0.021 rad (the residue: which of two keys' messages a live service read
# first around a command); one CI-like run's 0.053 rad (a cycle restarted after a start-up stall) was
# 0.005 rad excused. Validity and mode agree on 100 % of the samples.
OFFLINE_PHASE_MAE_CYCLES = 0.01
OFFLINE_SETPOINT_RMS_RAD = 0.05
OFFLINE_AGREEMENT = 0.95
# The bridge's re-run (issue 21): setpoint frames within 2 % in count, and equal to the recorded frame
# nearest in time (position within the encoding's resolution, same mode) for 95 % of them.
OFFLINE_TX_COUNT = 0.02
OFFLINE_TX_AGREEMENT = 0.95


def udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


@pytest.fixture
def loop_overrides(overrides):
    return {**overrides, "can.options.port": udp_port()}


def by_key(messages) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for m in messages:
        out.setdefault(m.key, []).append(json.loads(m.data))
    return out


def setpoint_frames(recorded: dict[str, list[dict]]) -> list[tuple[int, str, str, float, str]]:
    """(t_ns, leg, joint, position, mode) of every setpoint frame the bridge put on the bus."""
    node_joint = {}
    cfg = load_config(environ={})
    for leg, joint in keys.ALL_JOINTS:
        node_joint[cfg.node_id(leg, joint)] = (leg, joint)
    out = []
    for batch in recorded.get(keys.CAN_TX, []):
        for f in batch["frames"]:
            msg = can.Message(arbitration_id=f["arbitration_id"], data=bytes.fromhex(f["data_hex"]),
                              is_extended_id=False)
            frame = protocol.decode(msg)
            if frame.kind is protocol.FrameKind.SETPOINT:
                leg, joint = node_joint[frame.node]
                out.append((f["t_ns"], leg, joint, frame.signals["position"],
                            protocol.MODE_NAMES[frame.signals["mode"]]))
    return out


def assert_no_setpoint_outside_limits(frames, cfg) -> None:
    for _t, _leg, joint, position, _mode in frames:
        lim = cfg.limits(joint)
        assert lim.position_min - 1e-4 <= position <= lim.position_max + 1e-4, (joint, position)


def circular(a: np.ndarray) -> np.ndarray:
    return (a + 0.5) % 1.0 - 0.5


def online_phase_rmse_pct(recorded, leg: str, period_s: float, skip_s: float = 4.0) -> tuple[float, int]:
    truth = recorded[keys.sim_phase(leg)]
    t_truth = np.array([m["stamp_ns"] for m in truth], dtype=float)
    p_truth = np.array([m["phase"] for m in truth])
    est = [m for m in recorded[keys.gait_phase(leg)] if m["valid"] and m["input_stamp_ns"]]
    t_est = np.array([m["input_stamp_ns"] for m in est], dtype=float)
    p_est = np.array([m["phase"] for m in est])
    t_est, p_est = t_est[t_est > t_est[0] + skip_s * 1e9], p_est[t_est > t_est[0] + skip_s * 1e9]
    i = np.clip(np.searchsorted(t_truth, t_est) - 1, 0, len(t_truth) - 1)
    truth_at = (p_truth[i] + (t_est - t_truth[i]) / 1e9 / period_s) % 1.0
    err = circular(p_est - truth_at)
    return float(100 * np.sqrt(np.mean(err**2))), len(err)


def test_up_sim_records_the_whole_loop_walking(loop_overrides, tmp_path):
    rec = tmp_path / "run.mcap"
    duration = 20.0
    # replay: the phase is scored against the simulator's truth (the recorded gait's)
    proc = subprocess.run(exo_cmd(*set_args(loop_overrides), "up", "--sim", "--sim-mode", "replay", "--duration",
                                  str(duration), "--record", str(rec)), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    messages, scan = read_all(rec)
    assert scan.complete
    recorded = by_key(messages)
    cfg = load_config(overrides=loop_overrides, environ={})

    def rate(key: str) -> float:
        stamps = [m["stamp_ns"] for m in recorded.get(key, [])]
        return (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1e9) if len(stamps) > 1 else 0.0

    for leg, joint in keys.ALL_JOINTS:
        assert rate(keys.joint_state(leg, joint)) > 0.7 * cfg.bridge.state_publish_hz, (leg, joint)
        assert len(recorded.get(keys.trajectory(leg, joint), [])) >= 2, (leg, joint)
        setpoints = recorded.get(keys.joint_setpoint(leg, joint), [])
        tracking = [m for m in setpoints if m["mode"] == "track"]
        assert len(tracking) > 0.3 * len(setpoints), (leg, joint)  # it walks, not only holds
        span_s = (setpoints[-1]["stamp_ns"] - setpoints[0]["stamp_ns"]) / 1e9
        assert len(setpoints) / span_s > 0.7 * cfg.rates.control_hz, (leg, joint)
    for leg in keys.LEGS:
        assert rate(keys.gait_phase(leg)) > 0.5 * cfg.bridge.state_publish_hz
    assert len(recorded.get(keys.GAIT_PERIOD, [])) >= duration * cfg.rates.period_publish_hz * 0.5
    assert {keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.CAN_RX} <= set(recorded)

    frames = setpoint_frames(recorded)
    assert len(frames) > 1000
    assert_no_setpoint_outside_limits(frames, cfg)
    for msg in (m for k, v in recorded.items() if k.endswith("/setpoint") for m in v):
        lim = cfg.limits(msg["joint"])
        assert lim.position_min <= msg["position_rad"] <= lim.position_max

    offline_rerun_reproduces_the_run(rec, cfg, tmp_path)
    if not SCHREIBER.exists():
        pytest.skip(f"online vs offline phase error needs the real stride table ({SCHREIBER})")
    online_vs_offline_phase(recorded, cfg)


def offline_rerun_reproduces_the_run(rec, cfg, tmp_path) -> None:
    from exo.offline import rerun

    result = rerun(cfg, [rec], cfg.resolve(cfg.models.dir), tmp_path / "offline.mcap", progress=False)
    print(result.describe())
    checked = 0
    for k in result.keys:
        if k.key.endswith("/phase"):
            tolerance = OFFLINE_PHASE_MAE_CYCLES
        elif k.key.endswith("/setpoint"):
            tolerance = OFFLINE_SETPOINT_RMS_RAD
        else:
            continue
        # the same inputs over the same span (the recorder may lose outputs on a loaded machine, never add)
        assert k.rerun >= 0.95 * k.recorded, k
        assert k.agreement >= OFFLINE_AGREEMENT, k
        assert k.scored >= 0.5 * k.rerun and k.difference <= tolerance, k
        checked += 1
    assert checked == 8  # two legs' phases, six joints' setpoints
    # The bridge core re-run on the recorded frames and setpoints sends what the live bridge sent.
    (tx,) = [k for k in result.keys if k.key.startswith(keys.CAN_TX)]
    assert abs(tx.rerun - tx.recorded) <= OFFLINE_TX_COUNT * tx.recorded, tx
    assert tx.agreement >= OFFLINE_TX_AGREEMENT, tx


def online_vs_offline_phase(recorded, cfg) -> None:
    from bridge_can.sim.motion import load_replay_table, select_cycle
    from services.phase.evaluate import evaluate

    df, _synthetic = load_replay_table(cfg)
    cycle = select_cycle(df, cfg.sim.subject, cfg.sim.speed_m_s)
    rows = df[df["subject_key"] == cycle.subject_key]
    trial_speed = rows.groupby("trial_id")["speed_m_s"].transform("mean")
    rows = rows[np.isclose(trial_speed, cycle.speed_m_s)].reset_index(drop=True)
    offline = evaluate(rows, cfg.resolve(cfg.models.dir), cfg, None)["rmse_pct"]
    online = [online_phase_rmse_pct(recorded, leg, cycle.stride_time_s) for leg in keys.LEGS]
    err = math.sqrt(sum(r**2 * n for r, n in online) / sum(n for _r, n in online))
    print(f"phase circular RMSE online {err:.2f} % vs offline {offline:.2f} % (cycle {cycle.subject_key})")
    # Measured here: 0.28-0.53 pp, also with a second process taking half a core. The online
    # estimate is scored at its input's stamp, the frame's kernel arrival, so a bridge that reads
    # late does not count as phase error (before that stamp, 0.5-3.5 pp from run to run).
    assert abs(err - offline) <= PHASE_GAP_PP, (err, offline, online)


def timeline(mine: list[tuple[int, str]], around_ns: int, span_ms: float = 400.0) -> str:
    """The setpoint frames of one joint around `around_ns`, for a failure message."""
    near = [(round((t - around_ns) / 1e6, 1), mode) for t, mode in mine if abs(t - around_ns) < span_ms * 1e6]
    return ", ".join(f"{dt:+}ms {mode}" for dt, mode in near[:: max(1, len(near) // 40)])


def test_killed_service_is_held_restarted_and_walking_resumes(loop_overrides, tmp_path):
    rec = tmp_path / "kill.mcap"
    up = subprocess.Popen(exo_cmd(*set_args(loop_overrides), "up", "--sim", "--sim-mode", "replay", "--record",
                                  str(rec)), stderr=subprocess.PIPE, text=True)
    log = StderrLog(up)
    try:
        log.wait_for("all processes alive")
        time.sleep(6.0)  # walking
        pid = int(log.text.split("process=trajectory pid=")[1].split()[0])
        os.kill(pid, signal.SIGKILL)
        killed_ns = time.monotonic_ns()
        # restarted after its backoff and start-up (~0.2 s idle, seconds on a loaded machine)
        log.wait_for('service=trajectory event="service running"', count=2)
        time.sleep(5.0)  # walking again
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=90)
    text = log.finish()
    assert up.returncode == 0, text[-3000:]
    assert "process exited, restarting\" process=trajectory" in text
    recorded = by_key(read_all(rec)[0])
    cfg = load_config(overrides=loop_overrides, environ={})
    frames = setpoint_frames(recorded)
    assert_no_setpoint_outside_limits(frames, cfg)
    bridge_faults = [(round((f["stamp_ns"] - killed_ns) / 1e6), f["code"], f["active"])
                     for f in recorded.get(keys.FAULT, []) if f["source"] == "bridge"]
    for leg, joint in keys.ALL_JOINTS:
        mine = [(t, mode) for t, lg, jt, _p, mode in frames if (lg, jt) == (leg, joint)]
        last_track = max(t for t, mode in mine if mode == "track" and t < killed_ns)
        holds = [t for t, mode in mine if mode == "hold" and t > last_track]
        assert holds, (leg, joint)
        # the watchdog (50 ms) holds the joint; the margin covers scheduling on two shared cores
        assert (holds[0] - last_track) / 1e6 < cfg.bridge.setpoint_timeout_ms + 150, (
            f"{leg} {joint}: first hold {(holds[0] - last_track) / 1e6:.0f} ms after the last track frame\n"
            f"frames around the kill: {timeline(mine, killed_ns)}\nbridge faults (ms from kill): {bridge_faults}")
        resumed = [t for t, mode in mine if mode == "track" and t > holds[0]]
        assert resumed, f"{leg} {joint} never walked again:\n" + "\n".join(
            ln for ln in text.splitlines() if "trajectory" in ln and "fault" not in ln)[-3000:]
    faults = recorded.get(keys.FAULT, [])
    assert any(f["code"] == "setpoint_timeout" for f in faults)
    assert any(f["code"] == "process_restart" for f in faults)
    trajectory_pids = text.count("process=trajectory pid=")
    assert trajectory_pids == 2, text[-2000:]  # started, restarted once
