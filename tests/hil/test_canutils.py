"""can-utils as the independent peer on vcan0: frames the project did not make (`cansend`, `cangen`)
against real `exo bridge` + `exo sim pcb` processes."""

from __future__ import annotations

import subprocess
import time

import pytest
from conftest import wait_for
from helpers.can_rig import Rig, leg_nodes, node_of

from bridge_can import protocol
from bridge_can.protocol import FrameKind
from hil.conftest import IN_GUEST


@pytest.fixture
def rig(router, cfg, socketcan_overrides):
    rig = Rig("socketcan", cfg, socketcan_overrides, "replay", []).start()
    yield rig
    rig.close()  # asserts both processes exit 0: nothing crashed


def cansend(channel: str, arbitration_id: int, data: bytes) -> None:
    subprocess.run(["cansend", channel, f"{arbitration_id:03X}#{data.hex()}"], check=True, timeout=10)


def test_bad_frames_from_cansend_hold_the_leg_and_unknown_ids_never_reach_the_bridge(rig, vcan0):
    """Bad CRC and wrong DLC on a PCB's id: `frame_error` (hold) for that node's leg, cleared after a
    quiet heartbeat timeout. An unknown id: dropped by the bridge's kernel filter (not even counted),
    no fault. The bridge process survives all of it (rig.close checks its exit status)."""
    node = node_of(rig.cfg, "right", "knee_flexion")
    good = protocol.encode_state(node, 0.1, 0.0, 0, 0)
    bad_frame_holds_the_leg(rig, vcan0, good.arbitration_id, bytes(good.data[:-1]) + bytes([good.data[-1] ^ 0xFF]),
                            "crc")
    bad_frame_holds_the_leg(rig, vcan0, good.arbitration_id, bytes(good.data[:-1]), "length")
    t_unknown = time.monotonic()
    dropped_before = rig.bridge_health("dropped") or 0
    for _ in range(20):
        cansend(vcan0, 0x555, b"\x01\x02")
    time.sleep(1.0)
    assert (rig.bridge_health("dropped") or 0) == dropped_before, "an unknown id passed the kernel filter"
    assert not rig.faults("frame_error", since=t_unknown)
    assert rig.assert_every_setpoint_frame_safe() > 0


def bad_frame_holds_the_leg(rig: Rig, vcan0: str, arbitration_id: int, data: bytes, reason: str) -> None:
    assert wait_for(lambda: rig.bridge_health("legs_held") == 0, 5), "legs held before the case"
    t0 = time.monotonic()
    cansend(vcan0, arbitration_id, data)
    assert wait_for(lambda: rig.faults("frame_error", since=t0 - 0.5, leg="right"), 5), f"no frame_error ({reason})"
    assert wait_for(lambda: (rig.bridge_health(f"dropped:{reason}") or 0) >= 1, 5), rig.health.get("bridge")
    held = [s for s in rig.observer.of(FrameKind.SETPOINT, leg_nodes(rig.cfg, "right"), since=t0)
            if protocol.MODE_NAMES[s.frame.signals["mode"]] == "hold"]
    assert held, f"right leg not held after a bad {reason} frame"
    assert wait_for(lambda: rig.faults("frame_error", active=False, since=t0, leg="right"), 5), "never cleared"


def test_cangen_flood_of_foreign_ids_does_not_stop_the_control_frames(rig, vcan0):
    """`cangen -g 0` (as fast as the bus takes it) with ids the protocol does not use: hold frames keep
    flowing to every joint at the watchdog rate and (natively) no PCB goes silent."""
    # Niced: on the one-CPU guest the flood and the loop share a core; on a real bus it is another node.
    # In the guest a 0.05 ms gap (20 000 frames/s): a cangen that never sleeps would never let virtual
    # time move, and the loop's timers would never fire (docs/hil.md).
    gap_ms = "0.05" if IN_GUEST else "0"
    flood = subprocess.Popen(["nice", "-n", "10", "cangen", vcan0, "-g", gap_ms, "-I", "555", "-L", "8", "-D", "i",
                              "-p", "10"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        t0 = time.monotonic()
        time.sleep(3.0)
    finally:
        flood.terminate()
        flood.wait(10)
    foreign = [s for s in list(rig.observer.frames) if s.t >= t0 and s.msg.arbitration_id == 0x555]
    assert len(foreign) > 500, f"the flood did not reach the bus ({len(foreign)} frames)"
    for leg, joint in (("left", "hip_flexion"), ("right", "knee_flexion")):
        frames = rig.observer.of(FrameKind.SETPOINT, {node_of(rig.cfg, leg, joint)}, since=t0, until=t0 + 3.0)
        # The watchdog's 100 Hz holds at least: >= 50/s.
        assert len(frames) > 3.0 * 50, f"{leg} {joint}: {len(frames)} control frames in 3 s of flood"
    assert not rig.faults("pcb_silent", since=t0)
    assert rig.assert_every_setpoint_frame_safe() > 0
