"""Calibration of the joint encoders (issue 16, item 4): the estimator and its refusals, the stored
calibration, the bridge as the one boundary between the encoders' frame and the models', the reference
pose from the cohort's static trials, and the whole loop: `exo up --sim` with offset encoders,
`exo calibrate` live and from its recording, then a restarted loop in the models' convention."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time

import can
import numpy as np
import pytest
from conftest import DATA_DIR, SCHREIBER, exo_cmd, needs_data, run_exo, set_args, wait_for
from helpers.can_rig import Rig, free_udp_port, node_of
from helpers.stderr_log import StderrLog

from bridge_can import protocol
from bridge_can.calibration import (
    MIN_SAMPLES,
    CalibrationError,
    Series,
    estimate,
    reference_deg,
    series_from_frames,
)
from bridge_can.protocol import FrameKind
from recorder.reader import read_all
from shared import keys
from shared.config import load_config
from shared.messages import RawCanFrame
from shared.pilot_state import (
    CALIBRATION_JOINTS,
    PilotStateError,
    read_calibration,
    read_profile,
    write_calibration,
    write_profile,
)
from shared.pose import REFERENCE_POSE_DEG, REFERENCE_SD_DEG

RAW_C3D = DATA_DIR / "raw" / "schreiber2019_c3d"
# Encoder zeros of the simulated exoskeleton: every joint off, both signs, within the limits standing.
OFFSETS_DEG = {"left_hip_flexion": 4.0, "left_hip_abduction": -3.0, "left_knee_flexion": 6.0,
               "right_hip_flexion": -5.0, "right_hip_abduction": 2.5, "right_knee_flexion": -4.0}
# Recovered within this: encoder noise 0.02 deg and quantisation 0.022 deg, medians over >= 50 samples.
TOLERANCE_DEG = 0.1
SETTLE_DEG = 0.5  # how far a standing simulated joint may settle (noise, holds re-latched at a restart)


def standing_then_walking(offsets_deg, stand_s=1.5, walk_s=2.0, hz=200.0, seed=0) -> dict[str, Series]:
    """Encoder samples: upright (reference + offset, encoder noise), then walking (1 Hz, 20 deg)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name in CALIBRATION_JOINTS:
        s = Series()
        for t in np.arange(0.0, stand_s + walk_s, 1.0 / hz):
            base = math.radians(reference_deg(name) + offsets_deg[name])
            moving = t >= stand_s
            swing = math.radians(20.0) * math.sin(2 * math.pi * (t - stand_s)) if moving else 0.0
            vel = math.radians(20.0) * 2 * math.pi * math.cos(2 * math.pi * (t - stand_s)) if moving else 0.0
            s.add(float(t), base + swing + rng.normal(0.0, math.radians(0.02)), vel + rng.normal(0.0, 0.005))
        out[name] = s
    return out


def test_estimate_recovers_the_offsets_from_the_standing_span(cfg):
    got = estimate(standing_then_walking(OFFSETS_DEG), cfg)
    for name, offset in OFFSETS_DEG.items():
        assert got.zero_offset_deg[name] == pytest.approx(offset, abs=TOLERANCE_DEG), name
    assert got.span_s[0] == pytest.approx(0.0, abs=0.11) and got.span_s[1] == pytest.approx(1.5, abs=0.11)
    assert got.samples >= MIN_SAMPLES


def _modified(series: dict[str, Series], name: str, **fields) -> dict[str, Series]:
    s = series[name]
    series[name] = Series(**{"t_s": s.t_s, "position_rad": s.position_rad, "velocity_rad_s": s.velocity_rad_s,
                             **fields})
    return series


@pytest.mark.parametrize("case, expected", [
    ("walking", "joints moving: no 1 s in which every joint is slower than 5 deg/s"),
    ("short", "too few samples: left_hip_flexion has 40 state frames"),
    ("missing", "too few samples: right_knee_flexion has 0 state frames"),
    ("beyond", "offset beyond the bound: left_knee_flexion reads +25.4 deg standing"),
    ("nan", "non-finite encoder values: left_hip_abduction"),
    ("drift", "joints moving: right_hip_flexion drifts"),
])
def test_implausible_calibrations_are_refused_in_one_line(cfg, case, expected):
    if case == "walking":
        series = standing_then_walking(OFFSETS_DEG, stand_s=0.5)
    elif case == "short":
        series = standing_then_walking(OFFSETS_DEG, stand_s=0.2, walk_s=0.0)
    elif case == "missing":
        series = standing_then_walking(OFFSETS_DEG)
        series["right_knee_flexion"] = Series()
    elif case == "beyond":
        series = standing_then_walking({**OFFSETS_DEG, "left_knee_flexion": 25.0})
    elif case == "nan":
        series = standing_then_walking(OFFSETS_DEG)
        pos = list(series["left_hip_abduction"].position_rad)
        pos[10] = math.nan
        series = _modified(series, "left_hip_abduction", position_rad=pos)
    else:  # a slow slide (1.5 deg/s, under the motion threshold) of 2.25 deg over the standing span
        series = standing_then_walking(OFFSETS_DEG, walk_s=0.0)
        s = series["right_hip_flexion"]
        series = _modified(series, "right_hip_flexion",
                           position_rad=[p + math.radians(1.5) * t for p, t in zip(s.position_rad, s.t_s, strict=True)])
    with pytest.raises(CalibrationError) as err:
        estimate(series, cfg)
    assert expected in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_a_wider_bound_is_configurable(overrides):
    cfg = load_config(overrides={**overrides, "pilot.calibration_max_deg": 30.0}, environ={})
    got = estimate(standing_then_walking({**OFFSETS_DEG, "left_knee_flexion": 25.0}), cfg)
    assert got.zero_offset_deg["left_knee_flexion"] == pytest.approx(25.0, abs=TOLERANCE_DEG)


def test_state_frames_decode_into_encoder_series(cfg):
    frames = []
    for i in range(3):
        for leg, joint in keys.ALL_JOINTS:
            msg = protocol.encode_state(node_of(cfg, leg, joint), 0.1 * i, -0.5, 0, i)
            frames.append(RawCanFrame(t_ns=i * 5_000_000, arbitration_id=msg.arbitration_id,
                                      data_hex=bytes(msg.data).hex(), dlc=msg.dlc))
    frames.append(RawCanFrame(t_ns=0, arbitration_id=frames[0].arbitration_id, data_hex="00" * 8, dlc=8))  # bad CRC
    series = series_from_frames(frames, cfg)
    assert set(series) == set(CALIBRATION_JOINTS)
    for s in series.values():
        assert s.t_s == pytest.approx([0.0, 0.005, 0.01])
        assert s.position_rad == pytest.approx([0.0, 0.1, 0.2], abs=1e-4)
        assert s.velocity_rad_s == pytest.approx([-0.5] * 3, abs=1e-3)


# -- the stored calibration ----------------------------------------------------------------------------

def _calibration(offsets=None) -> dict:
    return {"zero_offset_deg": dict(offsets or OFFSETS_DEG), "source": "test", "calibrated_at": "2026-12-18T05:00:00Z"}


def test_calibration_and_profile_are_stored_together_and_each_writer_keeps_the_other(cfg):
    assert read_calibration(cfg) is None
    write_calibration(cfg, _calibration())
    assert read_profile(cfg)[1] == "config"  # calibrated, no profile announced yet
    profile = {"age_years": 41.0, "sex": "F", "height_m": 1.66, "mass_kg": 58.0}
    write_profile(cfg, profile)
    assert read_calibration(cfg) == _calibration()
    write_calibration(cfg, _calibration({**OFFSETS_DEG, "left_knee_flexion": -1.5}))
    assert read_profile(cfg)[0] == profile
    assert read_calibration(cfg)["zero_offset_deg"]["left_knee_flexion"] == -1.5


@pytest.mark.parametrize("text, reason", [
    ("[calibration]\nsource = 'x'\n", "no zero_offset_deg table"),
    ("[calibration.zero_offset_deg]\nleft_hip_flexion = 1.0\n", "missing ['left_hip_abduction'"),
    ("[calibration.zero_offset_deg]\n" + "".join(f"{j} = 1.0\n" for j in CALIBRATION_JOINTS) + "left_ankle = 2.0\n",
     "unknown joints ['left_ankle']"),
    ("[calibration.zero_offset_deg]\n" + "".join(f"{j} = {'nan' if j == 'right_knee_flexion' else 0.0}\n"
                                               for j in CALIBRATION_JOINTS), "right_knee_flexion = nan: not a finite"),
    ("[calibration.zero_offset_deg]\n" + "".join(f"{j} = {21.0 if j == 'left_hip_flexion' else 0.0}\n"
                                               for j in CALIBRATION_JOINTS), "+21.00 deg beyond ±20 deg"),
    ("[calibration\n", "unreadable pilot state"),
])
def test_a_corrupt_stored_calibration_is_reported_not_trusted(cfg, text, reason):
    from shared.pilot_state import state_path

    state_path(cfg).write_text(text)
    with pytest.raises(PilotStateError, match=r"calibration|pilot state") as err:
        read_calibration(cfg)
    assert reason in str(err.value), str(err.value)


def test_a_new_profile_leaves_a_corrupt_calibration_reported_not_healed(cfg):
    from shared.pilot_state import state_path

    for text in ("[calibration]\nzero_offset_deg = 'zero'\n",
                 "[calibration.zero_offset_deg]\nleft_knee_flexion = 90.0\n"):
        state_path(cfg).write_text(text)
        write_profile(cfg, {"age_years": 41.0, "sex": "F", "height_m": 1.66, "mass_kg": 58.0})
        assert read_profile(cfg)[0]["age_years"] == 41.0
        with pytest.raises(PilotStateError, match="invalid calibration"):
            read_calibration(cfg)


def test_pilot_show_lists_the_offsets_and_reports_a_corrupt_calibration(cfg, overrides):
    write_calibration(cfg, _calibration())
    shown = run_exo(*set_args(overrides), "pilot", "show", timeout=60)
    assert shown.returncode == 0, shown.stderr
    assert "calibration (" in shown.stdout and "from test at 2026-12-18T05:00:00Z" in shown.stdout
    assert "  left_knee_flexion       +6.00 deg" in shown.stdout, shown.stdout
    from shared.pilot_state import state_path

    state_path(cfg).write_text("[calibration.zero_offset_deg]\nleft_hip_flexion = 'zero'\n")
    shown = run_exo(*set_args(overrides), "pilot", "show", timeout=60)
    assert shown.returncode == 2 and len(shown.stderr.strip().splitlines()) == 1, shown.stderr
    assert "invalid calibration" in shown.stderr and "the bridge does not apply it" in shown.stderr


def test_calibrate_refuses_bad_arguments_in_one_line(overrides, tmp_path):
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello")
    for argv, what in ((("--from", str(not_mcap)), "recording: not an MCAP recording"),
                       (("--duration", "nan"), "--duration must be 0.5..60 s")):
        done = run_exo(*set_args(overrides), "calibrate", *argv, timeout=60)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert what in done.stderr, done.stderr


def test_live_calibration_is_refused_after_a_walk_and_without_a_bridge(router, cfg):
    """On a real router: a trajectory service that has walked (its health says so) makes the standing
    pose a held gait pose, not an upright one; no raw frames means no bridge."""
    import threading

    from exo.commands.calibrate import live_frames

    with pytest.raises(CalibrationError, match=r"no raw CAN frames on exo/can/rx in 0.6 s \(is the bridge"):
        live_frames(cfg, 0.6)
    stop = threading.Event()
    health = router.publisher(keys.health("trajectory"))

    def publish() -> None:
        while not stop.wait(0.05):
            health.put(service="trajectory", state="ok", uptime_s=1.0, counters={"mode:walk": 1, "mode:stand": 1})

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        with pytest.raises(CalibrationError, match="the loop has walked since it started"):
            live_frames(cfg, 0.6)
    finally:
        stop.set()
        thread.join()


# -- the bridge: the one boundary --------------------------------------------------------------------

@pytest.fixture
def calibrated_rig(router, cfg, overrides):
    """In-process bridge and tracking PCBs whose encoders read OFFSETS_DEG off; that calibration stored."""
    write_calibration(cfg, _calibration())
    rig = Rig("virtual", cfg, {**overrides, "sim.zero_offset_deg": OFFSETS_DEG}, "track", [])
    yield rig.start()
    rig.close()


def test_bridge_publishes_the_models_convention_and_puts_the_encoders_on_the_bus(calibrated_rig):
    rig = calibrated_rig
    assert wait_for(lambda: rig.bridge_health("calibrated") == 1, 5)
    for (leg, joint), state in rig.states.items():  # standing upright: the reference, whatever the encoder
        assert math.degrees(state.position_rad) == pytest.approx(REFERENCE_POSE_DEG[joint], abs=TOLERANCE_DEG)
        frames = rig.observer.of(FrameKind.STATE, {node_of(rig.cfg, leg, joint)})
        assert math.degrees(frames[-1].frame.signals["position"]) == pytest.approx(
            REFERENCE_POSE_DEG[joint] + OFFSETS_DEG[f"{leg}_{joint}"], abs=TOLERANCE_DEG)
    leg, joint = "right", "knee_flexion"
    node, target = node_of(rig.cfg, leg, joint), math.radians(10.0)  # in the models' convention
    t0 = time.monotonic()
    deadline = t0 + 5
    while time.monotonic() < deadline and abs(rig.states[(leg, joint)].position_rad - target) > math.radians(0.2):
        rig.setpoint(leg, joint, target)
        time.sleep(0.01)
    last = [s for s in rig.observer.of(FrameKind.SETPOINT, {node}, since=t0)][-1]
    assert math.degrees(last.frame.signals["position"]) == pytest.approx(10.0 + OFFSETS_DEG["right_knee_flexion"],
                                                                        abs=0.01)
    assert math.degrees(rig.states[(leg, joint)].position_rad) == pytest.approx(10.0, abs=0.2)  # it got there
    # A calibration stored meanwhile does not change the running bridge's frame (it applies from a start).
    write_calibration(rig.cfg, _calibration({name: 0.0 for name in CALIBRATION_JOINTS}))
    time.sleep(0.3)
    knee = rig.states[("left", "knee_flexion")]
    assert math.degrees(knee.position_rad) == pytest.approx(REFERENCE_POSE_DEG["knee_flexion"], abs=TOLERANCE_DEG)


def test_a_calibrated_setpoint_never_leaves_the_limits_on_the_bus(calibrated_rig):
    """The limits are the mechanism's, in the encoders' frame: a setpoint at a limit in the models'
    convention plus a positive offset is clamped on the bus, never sent beyond it."""
    rig = calibrated_rig
    leg, joint = "left", "knee_flexion"  # offset +6 deg: the models' 110 deg would be 116 on the bus
    lim, node = rig.cfg.limits(joint), node_of(rig.cfg, leg, joint)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not any(
            s.frame.signals["position"] > lim.position_max - 1e-3 for s in rig.observer.of(FrameKind.SETPOINT,
                                                                                                {node})[-3:]):
        rig.setpoint(leg, joint, lim.position_max, velocity=lim.velocity_max)
        time.sleep(0.01)
    assert wait_for(lambda: rig.faults("setpoint_clamped", leg=leg), 3)
    sent = [s.frame.signals["position"] for s in rig.observer.of(FrameKind.SETPOINT, {node})]
    assert max(sent) == pytest.approx(lim.position_max, abs=2e-4)
    assert rig.assert_every_setpoint_frame_safe() > 10


def test_a_corrupt_calibration_raises_a_fault_and_the_bridge_runs_uncalibrated(router, cfg, overrides):
    from shared.pilot_state import state_path

    state_path(cfg).write_text("[calibration.zero_offset_deg]\nleft_hip_flexion = 99.0\n")
    rig = Rig("virtual", cfg, {**overrides, "sim.zero_offset_deg": OFFSETS_DEG}, "track", [])
    try:
        rig.start()
        assert wait_for(lambda: rig.faults("calibration_invalid"), 5)
        assert "not applied" in rig.faults("calibration_invalid")[0].message
        assert rig.bridge_health("calibrated") == 0
        state = rig.states[("left", "knee_flexion")]  # the encoder's reading, as it is
        assert math.degrees(state.position_rad) == pytest.approx(REFERENCE_POSE_DEG["knee_flexion"] + 6.0, abs=0.1)
    finally:
        rig.close()


# -- the reference pose ----------------------------------------------------------------------------

@needs_data(RAW_C3D, SCHREIBER)
def test_reference_pose_is_the_cohorts_static_pose_in_the_models_convention():
    from shared.gaitdata.static_pose import check_pipeline, static_poses, summary

    checked = check_pipeline(RAW_C3D, SCHREIBER, trials=4)  # the angle pipeline reproduces the table's
    assert len(checked) >= 12
    assert max(abs(c["bias"]) for c in checked) < 0.1 and max(c["rms"] for c in checked) < 0.5, checked
    poses = static_poses(RAW_C3D)
    assert len(poses) >= 20
    for joint, (mean, sd) in summary(poses).items():
        assert REFERENCE_POSE_DEG[joint] == pytest.approx(mean, abs=0.01), joint
        assert REFERENCE_SD_DEG[joint] == pytest.approx(sd, abs=0.01), joint


# -- the whole loop --------------------------------------------------------------------------------

def _up(argv: list[str], rec) -> tuple[subprocess.Popen, StderrLog]:
    up = subprocess.Popen(exo_cmd(*argv, "up", "--sim", "--sim-mode", "track", "--no-announce", "--record", str(rec)),
                          stderr=subprocess.PIPE, text=True)
    log = StderrLog(up)
    log.wait_for("all processes alive")
    return up, log


def _down(up: subprocess.Popen, log: StderrLog) -> None:
    if up.poll() is None:
        up.send_signal(signal.SIGINT)
    try:
        assert up.wait(timeout=60) == 0, log.text[-3000:]
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(10)


def _offsets(stdout: str) -> dict[str, float]:
    return {line.split()[0]: float(line.split()[3]) for line in stdout.splitlines() if "zero offset" in line}


def _positions(messages, cfg) -> dict[str, dict]:
    """Per (leg, joint), [(log time ns, position rad)]: states and setpoints on Zenoh, state and setpoint
    frames on the bus."""
    by_node = {node_of(cfg, leg, joint): (leg, joint) for leg, joint in keys.ALL_JOINTS}
    out: dict[str, dict] = {"state": {}, "setpoint": {}, "rx": {}, "tx": {}}
    for m in messages:
        data = json.loads(m.data)
        if m.key.startswith("exo/joint/"):
            kind = m.key.rsplit("/", 1)[1]
            out[kind].setdefault((data["leg"], data["joint"]), []).append((m.log_time_ns, data["position_rad"]))
        elif m.key in (keys.CAN_RX, keys.CAN_TX):
            for f in data["frames"]:
                found = protocol.classify(f["arbitration_id"])
                if found and found[1] in by_node and found[0] in (FrameKind.STATE, FrameKind.SETPOINT):
                    frame = protocol.decode(can.Message(arbitration_id=f["arbitration_id"],
                                                        data=bytes.fromhex(f["data_hex"]), is_extended_id=False))
                    out["rx" if m.key == keys.CAN_RX else "tx"].setdefault(by_node[found[1]], []).append(
                        (m.log_time_ns, frame.signals["position"]))
    return out


@pytest.mark.slow
def test_calibrate_live_then_the_restarted_bridge_puts_the_loop_in_the_models_convention(overrides, tmp_path):
    """`exo up --sim` on offset encoders; `exo calibrate` live while standing; the bridge killed and
    restarted by the supervisor applies it: states on Zenoh in the models' convention, frames on the bus
    in the encoders', and no joint moves at the change of frame. Then walking refuses a calibration, and
    the recording gives the same offsets."""
    cfg = load_config(overrides=overrides, environ={})
    argv = set_args({**overrides, "can.options.port": free_udp_port(),
                     **{f"sim.zero_offset_deg.{name}": offset for name, offset in OFFSETS_DEG.items()}})
    rec = tmp_path / "loop.mcap"
    up, log = _up(argv, rec)
    try:
        time.sleep(1.0)  # standing upright, as the simulated pilot does before any walk
        done = run_exo(*argv, "calibrate", timeout=60)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "the bridge applies it from its next start" in done.stdout
        os.kill(int(log.text.split("process=bridge pid=")[1].split()[0]), signal.SIGKILL)
        log.wait_for('service=bridge event="calibration applied"', timeout_s=60)
        time.sleep(1.5)  # standing, calibrated
        walk = run_exo(*argv, "pilot", "command", "--mode", "walk", "--speed", "0.6", timeout=60)
        assert walk.returncode == 0, walk.stderr
        refused = run_exo(*argv, "calibrate", timeout=60)
        assert refused.returncode == 2, refused.stderr  # one line after the session's own log lines
        assert refused.stderr.strip().splitlines()[-1].startswith("exo calibrate: refused: the loop is walking")
    finally:
        _down(up, log)
    messages, _scan = read_all(rec)
    t_walk = next(m.log_time_ns for m in messages if m.key == keys.PILOT_COMMAND)
    t_cal = next(m.log_time_ns for m in messages if m.key == keys.health("bridge")
                 and json.loads(m.data)["counters"].get("calibrated") == 1)
    seen = _positions(messages, cfg)
    # The offsets are those of the pose the joints stood in: a simulated joint settles away from its
    # upright start (a hold latched 0.1 deg off it was seen), and the recording shows by how much.
    settled = {f"{leg}_{joint}": float(np.ptp(np.degrees([p for t, p in seen["rx"][(leg, joint)] if t < t_cal])))
               for leg, joint in keys.ALL_JOINTS}
    stored = read_calibration(cfg)
    assert stored is not None and stored["source"] == "live"
    replayed = run_exo(*argv, "calibrate", "--from", str(rec), "--dry-run", timeout=60)
    assert replayed.returncode == 0, replayed.stderr
    for name, offset in OFFSETS_DEG.items():
        assert settled[name] < SETTLE_DEG, (name, settled[name])
        within = TOLERANCE_DEG + settled[name]
        assert stored["zero_offset_deg"][name] == pytest.approx(offset, abs=within), (name, settled[name])
        assert _offsets(replayed.stdout)[name] == pytest.approx(offset, abs=within), (name, settled[name])
    for leg, joint in keys.ALL_JOINTS:
        reference, offset = REFERENCE_POSE_DEG[joint], OFFSETS_DEG[f"{leg}_{joint}"]
        standing = {kind: np.degrees([p for t, p in series[(leg, joint)] if t < t_walk])
                    for kind, series in seen.items()}
        calibrated = {kind: np.degrees([p for t, p in series[(leg, joint)] if t_cal + 5e8 < t < t_walk])
                      for kind, series in seen.items()}
        assert min(len(v) for v in calibrated.values()) > 20, (leg, joint, {k: len(v) for k, v in calibrated.items()})
        # Zenoh: the models' convention; the bus: the encoders'. The pose itself may settle by a few
        # tenths around the reference (holds re-latched at the bridge's restart); the frames' relation
        # is exact: the bus reads the offset above Zenoh.
        median = {kind: float(np.median(v)) for kind, v in calibrated.items()}
        for kind, expected in (("state", reference), ("setpoint", reference), ("rx", reference + offset),
                               ("tx", reference + offset)):
            assert median[kind] == pytest.approx(expected, abs=SETTLE_DEG), (leg, joint, kind)
        for bus, zenoh in (("rx", "state"), ("tx", "setpoint")):
            assert median[bus] - median[zenoh] == pytest.approx(offset, abs=TOLERANCE_DEG), (leg, joint, bus)
        # No joint moved while standing, not at the bridge's restart either: a frame carried across it
        # would have moved each by its offset (2.5 deg at the least here); noise and settling stay < 0.5.
        assert np.ptp(standing["rx"]) < 0.5, (leg, joint, standing["rx"].min(), standing["rx"].max())
        assert np.abs(standing["tx"] - (reference + offset)).max() < 0.5, (leg, joint)
