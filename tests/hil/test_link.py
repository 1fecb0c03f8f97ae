"""SocketCAN faults under a tracking bridge: the interface taken down and up again, and a transmit
queue that overflows (a token-bucket qdisc slower than the traffic: ENOBUFS)."""

from __future__ import annotations

import itertools
import subprocess
import time

import pytest
from conftest import wait_for
from helpers.can_rig import Rig, node_of
from test_bridge import Streamer, modes

from bridge_can import protocol
from bridge_can.protocol import FrameKind
from shared import keys


@pytest.fixture
def rig(router, cfg, socketcan_overrides):
    rig = Rig("socketcan", cfg, socketcan_overrides, "track", []).start()
    yield rig
    rig.close()


def ip(*args: str) -> None:
    subprocess.run(["ip", "link", "set", *args], check=True, timeout=10)


def test_interface_down_and_up_holds_reports_and_recovers_without_restart(rig, vcan0):
    nodes = {node_of(rig.cfg, *lj) for lj in keys.ALL_JOINTS}
    with Streamer(rig):
        assert wait_for(lambda: "track" in modes(rig.observer.of(FrameKind.SETPOINT, nodes)), 5)
        t_down = time.monotonic()
        ip(vcan0, "down")
        try:
            assert wait_for(lambda: rig.faults("bus_error", since=t_down - 0.5), 5), "interface down not reported"
            time.sleep(1.0)
            assert rig.bridge_health("legs_held") == 2 or rig.health["bridge"].state == "fault"
        finally:
            ip(vcan0, "up")
        t_up = time.monotonic()
        assert wait_for(lambda: rig.faults("bus_error", active=False, since=t_up - 0.5), 10), "bus never reopened"
        assert wait_for(lambda: "track" in modes(rig.observer.of(FrameKind.SETPOINT, nodes, since=t_up)), 10), \
            "tracking never resumed"
        first = min(s.t for s in rig.observer.of(FrameKind.SETPOINT, nodes, since=t_up))
        # The first frames after the outage hold the joints; tracking resumes from there in bounded steps.
        assert modes(rig.observer.of(FrameKind.SETPOINT, nodes, since=first, until=first + 0.005))[:1] in (
            ["hold"], ["track"])
    assert all(child.poll() is None for child in rig.children), "a process died with the interface"
    # Counted in the bridge's health, which goes out every 1/health_hz: it may lag the recovery.
    assert wait_for(lambda: (rig.bridge_health("reconnects") or 0) >= 1, 2), rig.bridge_health("reconnects")
    assert rig.assert_every_setpoint_frame_safe() > 0


def test_full_transmit_queue_is_counted_and_never_reorders_or_delays_setpoints(rig, vcan0):
    """A qdisc that passes fewer frames than the loop sends, holding at most a few: sends fail with
    ENOBUFS. The bridge counts and reports it, keeps the bus open, and what does reach the bus is in
    order (each node's counter +1) and no older than the freshness window when it gets there."""
    tx: list = []
    rig.tester.subscribe(keys.CAN_TX, lambda m, k: tx.extend(m.frames))
    with Streamer(rig):
        assert wait_for(lambda: rig.bridge_health("setpoints_sent"), 5)
        t0 = time.monotonic()
        subprocess.run(["tc", "qdisc", "add", "dev", vcan0, "root", "tbf", "rate", "64kbit", "burst", "64",
                        "limit", "64"], check=True, timeout=10)
        try:
            assert wait_for(lambda: (rig.bridge_health("tx_queue_full") or 0) > 0, 5), rig.health.get("bridge")
            assert wait_for(lambda: rig.faults("can_tx_queue_full", since=t0 - 0.5), 5)
            time.sleep(1.0)
        finally:
            subprocess.run(["tc", "qdisc", "del", "dev", vcan0, "root"], check=True, timeout=10)
        t1 = time.monotonic()
        assert wait_for(lambda: rig.faults("can_tx_queue_full", active=False, since=t1 - 0.5), 5)
        time.sleep(0.5)
    assert not rig.faults("bus_error", since=t0), "a full queue taken for a failed bus"
    max_age_s = rig.cfg.bridge.setpoint_max_age_ms / 1e3
    sent_at = {(f.arbitration_id, f.data_hex): f.t_ns / 1e9 for f in tx}
    for node in {node_of(rig.cfg, *lj) for lj in keys.ALL_JOINTS}:
        seen = rig.observer.of(FrameKind.SETPOINT, {node}, since=t0 - 0.5)
        assert len(seen) > 20
        for a, b in itertools.pairwise(seen):
            assert b.frame.signals["counter"] == (a.frame.signals["counter"] + 1) % protocol.COUNTER_MODULO, \
                f"node {node}: setpoint frames out of order or lost after being counted as sent"
        for s in seen:
            t_sent = sent_at.get((s.msg.arbitration_id, bytes(s.msg.data).hex()))
            if t_sent is not None:
                assert s.t - t_sent < max_age_s, f"node {node}: on the bus {s.t - t_sent:.3f} s after it was sent"
    assert rig.assert_every_setpoint_frame_safe() > 0
