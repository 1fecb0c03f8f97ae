"""`exo report` on a recording made here: a real recorder and a real publisher on a real router."""

from __future__ import annotations

import json
import math
import re
import threading
import time

from conftest import run_exo

from recorder.recorder import Recorder
from shared import keys
from shared.messages import STATUS_HOLDING
from shared.node import Node


def _publish_a_walk(node: Node, seconds: float, stop: threading.Event) -> None:
    pubs: dict[str, object] = {}

    def pub(key):
        return pubs.get(key) or pubs.setdefault(key, node.publisher(key))

    grid = [i / 20 for i in range(21)]
    start, i = time.monotonic(), 0
    while not stop.is_set() and (t := time.monotonic() - start) < seconds:
        phase = (t / 1.0) % 1.0
        holding = t > seconds * 0.7
        for leg, joint in keys.ALL_JOINTS:
            angle = 0.4 * math.sin(2 * math.pi * phase)
            pub(keys.joint_state(leg, joint)).put(leg=leg, joint=joint, position_rad=angle, velocity_rad_s=0.0,
                                                  status=STATUS_HOLDING if holding else 0)
            pub(keys.joint_setpoint(leg, joint)).put(leg=leg, joint=joint, position_rad=angle * 1.05,
                                                     velocity_rad_s=0.0, mode="hold" if holding else "track",
                                                     input_stamp_ns=time.monotonic_ns() - 3_000_000)
        for leg in keys.LEGS:
            pub(keys.sim_phase(leg)).put(leg=leg, phase=phase, uncertainty=0.0, valid=True)
            pub(keys.gait_phase(leg)).put(leg=leg, phase=(phase + 0.01) % 1.0, uncertainty=0.05, valid=t > 0.2,
                                          input_stamp_ns=time.monotonic_ns() - 1_500_000)  # CAN → phase ≥ 1.5 ms
        if i % 20 == 0:
            pub(keys.GAIT_PERIOD).put(period_s=1.0, std_s=0.05, prior_s=1.02, prior_std_s=0.1, speed_m_s=0.8)
            for leg, joint in keys.ALL_JOINTS:
                pub(keys.trajectory(leg, joint)).put(
                    leg=leg, joint=joint, knot_phase=grid[:12], knot_angle_rad=[0.1] * 12, phase=grid,
                    position_rad=[0.4 * math.sin(2 * math.pi * p) for p in grid], velocity_rad_s=[0.0] * 21,
                    period_s=1.0, speed_m_s=0.8)
        if i == 5:
            pub(keys.PILOT_PROFILE).put(age_years=30.0, sex="F", height_m=1.7, mass_kg=60.0)
            pub(keys.PILOT_COMMAND).put(mode="walk", speed_m_s=0.8)
        if i == 40:
            node.fault("setpoint_stale", "no setpoint for 60 ms", severity="hold", leg="left")
        if i == 50:  # a service that could not run for 120 ms says so in its health
            now = time.monotonic_ns()
            stall = (now - 150_000_000, now - 30_000_000)
            node.health_extra.append(lambda stall=stall: {"stalls_ns": [stall]})
            node.publish_health()
            node.health_extra.pop()
        i += 1
        time.sleep(0.01)


def test_report_writes_html_with_every_plot(router, cfg, tmp_path):
    out = tmp_path / "walk.mcap"
    with Node("recorder", cfg) as rec_node:
        recorder = Recorder(rec_node, cfg, out)
        recorder.start()
        with Node("walker", cfg) as walker:
            time.sleep(0.3)
            stop = threading.Event()
            _publish_a_walk(walker, 1.5, stop)
        time.sleep(0.3)
        recorder.stop()
    assert recorder.written > 500

    report_dir = tmp_path / "report"
    done = run_exo("report", str(out), "--out", str(report_dir), "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    page = (report_dir / "index.html").read_text()
    images = re.findall(r"<img src='([^']+)'", page)
    assert set(images) == {"joints.png", "tracking.png", "phase.png", "period.png", "trajectories.png",
                           "latency.png", "timeline.png", "recorder_lag.png", "window0.png"}
    for name in images:
        data = (report_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert "hold walker:setpoint_stale" in page  # the fault in the summary table
    assert keys.joint_setpoint("left", "knee_flexion") in page and "recorder lag p99" in page
    for word in ("drops", "gaps", "malformed", "shed in transport", "Models", "walk"):
        assert word in page, word
    summary = json.loads(done.stdout)
    assert summary["messages"] == recorder.written and summary["complete"]
    assert summary["recorder"]["drops"] == 0 and summary["faults"] == {"hold walker:setpoint_stale": 1}
    assert summary["run_id"] and summary["windows"][0]["title"] == "start of walking"
    states = summary["keys"][keys.joint_state("left", "hip_flexion")]
    assert 40 < states["rate_hz"] < 120 and 0 <= states["recorder_lag_p50_ms"] < 1000
    # loop latency from the services' stamps, apart from the recorder's lag
    loop = summary["loop_latency"]
    assert 1.5 <= loop["can_to_phase_ms"]["p50"] < 100 and 3.0 <= loop["can_to_setpoint_computed_ms"]["p50"] < 100
    # tracking error = setpoint − measured = 0.05 · angle while tracking: RMS 0.05 · 0.4 rad / √2 ≈ 0.8°
    # (plus the jitter between a setpoint's stamp and the states around it on a loaded machine)
    tracking = summary["tracking_error"]["left/hip_flexion"]
    assert 0.5 < tracking["rms_deg"] < 1.5 and tracking["rms_deg"] < tracking["max_abs_deg"] < 4.0
    assert [(c["mode"], c["speed_m_s"]) for c in summary["commands"]] == [("walk", 0.8)]
    stalls = summary["stalls"]["walker"]
    assert stalls["count"] == 1 and stalls["longest_ms"] == 120.0 and 0 < stalls["longest_at_s"] < 2.0
    assert "stalls (a tick" in page
    assert [p["sex"] for p in summary["profiles"]] == ["F"]


def _write_series(path, cfg, start_s: float, files: int = 1, unheard: str = "") -> str:
    """A recording as the recorder writes it (without processes): `files` files of one series; `unheard`:
    the processes whose last words it did not hear (its `record_unheard` metadata)."""
    from recorder.writer import RecordingWriter
    from shared.messages import JointState, encode

    mono0, offset = int(start_s * 1e9), 1_700_000_000_000_000_000
    writer = RecordingWriter(path, cfg.record, {}, [], clock=lambda: (mono0 + offset, mono0))
    writer.open_next()
    for f in range(files):
        if f:
            writer.rotate()
        for i in range(50):
            stamp = mono0 + int((f * 50 + i) * 1e7)
            msg = JointState(stamp_ns=stamp, source="bridge", seq=f * 50 + i, leg="left", joint="knee_flexion",
                             position_rad=0.1, velocity_rad_s=0.0)
            writer.write(stamp + offset, keys.joint_state("left", "knee_flexion"), encode(msg))
    if unheard:
        writer.add_metadata("record_unheard", {"processes": unheard, "waited_s": "2.0"})
    writer.close()
    return writer.run_id


def test_report_gives_one_report_per_run_never_a_merged_timeline(cfg, tmp_path):
    series_id = _write_series(tmp_path / "exo-a.mcap", cfg, 100.0, files=2)  # exo-a.mcap, exo-a-001.mcap
    other_id = _write_series(tmp_path / "exo-b.mcap", cfg, 2500.0)  # 40 minutes later, another run
    assert series_id != other_id
    files = sorted(str(p) for p in tmp_path.glob("exo-*.mcap"))
    assert len(files) == 3
    out = tmp_path / "report"
    done = run_exo("report", *files, "--out", str(out), "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout)
    runs = summary["runs"]
    assert [r["run_id"] for r in runs] == [series_id, other_id]
    assert [len(r["files"]) for r in runs] == [2, 1] and all(r["duration_s"] < 2 for r in runs)
    assert runs[0]["messages"] == 100 and runs[0]["keys"][keys.joint_state("left", "knee_flexion")]["gaps"] == 0
    index = (out / "index.html").read_text()
    assert "exo-a/index.html" in index and "exo-b/index.html" in index
    assert (out / "exo-a" / "index.html").exists() and (out / "exo-b" / "joints.png").exists()


def test_report_names_the_processes_whose_last_words_the_recorder_missed(cfg, tmp_path):
    """The recorder's `record_unheard` metadata (docs/recording.md, the end of a run) reaches the
    reader: in the JSON, as a note in the HTML, and one line on stderr; still exit 0."""
    _write_series(tmp_path / "exo-u.mcap", cfg, 100.0, unheard="phase,bridge")
    out = tmp_path / "report"
    done = run_exo("report", str(tmp_path / "exo-u.mcap"), "--out", str(out), "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout)["record_unheard"] == ["bridge", "phase"]
    assert "without the last words of bridge, phase" in done.stderr.strip().splitlines()[-1], done.stderr
    assert "without the last words of" in (out / "index.html").read_text()
    _write_series(tmp_path / "exo-h.mcap", cfg, 100.0)
    heard = run_exo("report", str(tmp_path / "exo-h.mcap"), "--out", str(tmp_path / "r2"), "--json")
    assert json.loads(heard.stdout)["record_unheard"] == [] and "last words" not in heard.stderr


def test_a_restarted_recorder_continues_the_run_of_its_series(cfg, tmp_path):
    from recorder.writer import RecordingWriter

    first = _write_series(tmp_path / "run.mcap", cfg, 100.0)
    restarted = RecordingWriter(tmp_path / "run.mcap", cfg.record, {}, [], keep_existing=True)
    assert restarted.open_next().name == "run-001.mcap"  # never truncates its predecessor's file
    restarted.close()
    assert restarted.run_id == first
    assert RecordingWriter(tmp_path / "new.mcap", cfg.record, {}, [], keep_existing=True).run_id != first
