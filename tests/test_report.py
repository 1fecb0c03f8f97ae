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
                                                     velocity_rad_s=0.0, mode="hold" if holding else "track")
        for leg in keys.LEGS:
            pub(keys.sim_phase(leg)).put(leg=leg, phase=phase, uncertainty=0.0, valid=True)
            pub(keys.gait_phase(leg)).put(leg=leg, phase=(phase + 0.01) % 1.0, uncertainty=0.05, valid=t > 0.2)
        if i % 20 == 0:
            pub(keys.GAIT_PERIOD).put(period_s=1.0, std_s=0.05, prior_s=1.02, prior_std_s=0.1, speed_m_s=0.8)
            for leg, joint in keys.ALL_JOINTS:
                pub(keys.trajectory(leg, joint)).put(
                    leg=leg, joint=joint, knot_phase=grid[:12], knot_angle_rad=[0.1] * 12, phase=grid,
                    position_rad=[0.4 * math.sin(2 * math.pi * p) for p in grid], velocity_rad_s=[0.0] * 21,
                    period_s=1.0, speed_m_s=0.8)
        if i == 40:
            node.fault("setpoint_stale", "no setpoint for 60 ms", severity="hold", leg="left")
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
    assert set(images) == {"joints.png", "phase.png", "period.png", "trajectories.png", "latency.png",
                           "timeline.png"}
    for name in images:
        data = (report_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    assert "hold walker:setpoint_stale" in page  # the fault in the summary table
    assert keys.joint_setpoint("left", "knee_flexion") in page and "latency p99" in page
    summary = json.loads(done.stdout)
    assert summary["messages"] == recorder.written and summary["complete"]
    assert summary["recorder"]["drops"] == 0 and summary["faults"] == {"hold walker:setpoint_stale": 1}
    states = summary["keys"][keys.joint_state("left", "hip_flexion")]
    assert 40 < states["rate_hz"] < 120 and 0 <= states["latency_p50_ms"] < 1000
