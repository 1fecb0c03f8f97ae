"""The closed-loop and drill tests accept a setpoint timeout only where the machine stalled
(`helpers.continuity.unexplained_timeouts`): the check itself must tell the two apart."""

from __future__ import annotations

import json
from types import SimpleNamespace

from helpers.continuity import unexplained_timeouts

from shared.config import load_config

MS = 1_000_000
WALL = 10**18  # wall minus monotonic


def setpoint(t_ms: float, delay_ms: float = 1.0) -> SimpleNamespace:
    data = {"leg": "left", "joint": "knee_flexion", "stamp_ns": int(t_ms * MS), "position_rad": 0.1,
            "mode": "track", "source": "trajectory", "seq": 0}
    return SimpleNamespace(key="exo/joint/left/knee_flexion/setpoint", data=json.dumps(data),
                           log_time_ns=WALL + int((t_ms + delay_ms) * MS))


def timeout_fault(t_ms: float) -> SimpleNamespace:
    data = {"code": "setpoint_timeout", "active": True, "leg": "left", "joint": "knee_flexion",
            "stamp_ns": int(t_ms * MS)}
    return SimpleNamespace(key="exo/fault", data=json.dumps(data), log_time_ns=WALL + int(t_ms * MS))


def stall_health(a_ms: float, b_ms: float) -> SimpleNamespace:
    return SimpleNamespace(key="exo/health/bridge", data=json.dumps({"stalls_ns": [[a_ms * MS, b_ms * MS]]}),
                           log_time_ns=WALL + int(b_ms * MS))


def test_a_timeout_amid_a_fresh_stream_is_unexplained_and_a_stall_or_pause_explains_one():
    cfg = load_config(environ={})
    stream = [setpoint(t) for t in range(0, 1000, 10)]
    assert unexplained_timeouts([*stream, timeout_fault(500)], cfg, WALL)
    assert not unexplained_timeouts([*stream, timeout_fault(500), stall_health(420, 490)], cfg, WALL)
    paused = [s for s in stream if not 430 <= json.loads(s.data)["stamp_ns"] / MS < 500]
    assert not unexplained_timeouts([*paused, timeout_fault(500)], cfg, WALL)
    late = [setpoint(t, delay_ms=80.0 if 400 <= t <= 500 else 1.0) for t in range(0, 1000, 10)]
    assert not unexplained_timeouts([*late, timeout_fault(500)], cfg, WALL)  # too old for the bridge
