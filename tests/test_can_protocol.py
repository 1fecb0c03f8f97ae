"""The joint-PCB protocol: every frame type round-trips through the DBC; corrupt frames are refused."""

import math

import can
import pytest

from bridge_can import protocol
from bridge_can.protocol import FrameError, FrameKind, UnsafeSetpointError
from shared import keys
from shared.config import load_config

CFG = load_config(environ={})


def test_dbc_layouts_are_classic_can_with_counter_and_crc():
    db = protocol.database()
    assert {m.name for m in db.messages} == {k.value for k in FrameKind}
    for message in db.messages:
        assert message.length <= 8 and not message.is_extended_frame
        names = {s.name for s in message.signals}
        assert {"counter", "crc"} <= names
        assert message.get_signal_by_name("counter").length == 4


@pytest.mark.parametrize("joint", keys.JOINTS)
def test_signal_ranges_cover_joint_limits_with_margin(joint):
    lim = CFG.limits(joint)
    for kind in (FrameKind.STATE, FrameKind.SETPOINT):
        msg = protocol.database().get_message_by_name(kind.value)
        pos, vel = msg.get_signal_by_name("position"), msg.get_signal_by_name("velocity")
        assert pos.minimum < lim.position_min - math.radians(30)
        assert pos.maximum > lim.position_max + math.radians(30)
        assert vel.maximum > 2 * lim.velocity_max and vel.minimum < -2 * lim.velocity_max


def test_state_round_trip():
    msg = protocol.encode_state(5, 1.23456, -4.321, 0x21, 19)
    assert msg.arbitration_id == 0x185 and not msg.is_extended_id
    frame = protocol.decode(msg)
    assert (frame.kind, frame.node, frame.name) == (FrameKind.STATE, 5, "State")
    assert frame.signals["position"] == pytest.approx(1.23456, abs=protocol.POSITION_RESOLUTION_RAD)
    assert frame.signals["velocity"] == pytest.approx(-4.321, abs=protocol.VELOCITY_RESOLUTION_RAD_S)
    assert frame.signals["status"] == 0x21 and frame.signals["counter"] == 19 % 16


@pytest.mark.parametrize("mode", ["off", "hold", "track"])
def test_setpoint_round_trip_and_limits_on_the_wire(mode):
    lim = CFG.limits("hip_flexion")
    msg = protocol.encode_setpoint(1, lim.position_max, -lim.velocity_max, mode, 7, lim)
    assert msg.arbitration_id == 0x101
    frame = protocol.decode(msg)
    assert protocol.MODE_NAMES[frame.signals["mode"]] == mode and frame.signals["counter"] == 7
    # Rounding onto the signal grid goes inwards: the value on the wire never exceeds the limit.
    assert lim.position_min <= frame.signals["position"] <= lim.position_max
    assert abs(frame.signals["velocity"]) <= lim.velocity_max


def test_heartbeat_and_stop_round_trip():
    hb = protocol.decode(protocol.encode_heartbeat(3, "fault", 4))
    assert (hb.kind, hb.node, hb.signals["pcb_state"]) == (FrameKind.HEARTBEAT, 3, protocol.PCB_STATES["fault"])
    stop_msg = protocol.encode_stop("stop", 2)
    assert stop_msg.arbitration_id == 0x000  # highest priority on the bus
    stop = protocol.decode(stop_msg)
    assert (stop.kind, stop.node, stop.signals["command"]) == (FrameKind.STOP, 0, 1)
    assert protocol.decode(protocol.encode_stop("release", 3)).signals["command"] == 0


@pytest.mark.parametrize(("position", "velocity"), [(2.0, 0.0), (-1.0, 0.0), (0.1, 50.0), (math.nan, 0.0),
                                                    (0.1, math.inf)])
def test_encoder_refuses_unsafe_setpoints(position, velocity):
    with pytest.raises(UnsafeSetpointError):
        protocol.encode_setpoint(1, position, velocity, "track", 0, CFG.limits("hip_flexion"))


def _corrupt(msg, data):
    return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)


def test_corrupt_frames_are_refused_with_a_reason():
    good = protocol.encode_state(2, 0.5, 0.0, 0, 1)
    flipped = bytearray(good.data)
    flipped[0] ^= 0x01
    cases = {
        "crc": _corrupt(good, bytes(flipped)),
        "length": _corrupt(good, bytes(good.data[:-1])),
        "unknown_id": can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False),
        "frame_type": can.Message(arbitration_id=0x182, data=good.data, is_extended_id=True),
    }
    for reason, msg in cases.items():
        with pytest.raises(FrameError) as info:
            protocol.decode(msg)
        assert info.value.reason == reason
    bad_mode = protocol.database().get_message_by_name("Setpoint").encode(
        {"position": 0, "velocity": 0, "mode": 3, "counter": 0, "crc": 0}, strict=False)
    crc = protocol._crc_of(0x101, bad_mode)
    bad_mode = bad_mode[:-1] + bytes([crc])
    with pytest.raises(FrameError, match="value"):
        protocol.decode(can.Message(arbitration_id=0x101, data=bad_mode, is_extended_id=False))


def test_ids_classify_and_crc_known_value():
    assert protocol.classify(0x184) == (FrameKind.STATE, 4)
    assert protocol.classify(0x104) == (FrameKind.SETPOINT, 4)
    assert protocol.classify(0x706) == (FrameKind.HEARTBEAT, 6)
    assert protocol.classify(0x300) is None
    assert protocol.crc8(b"123456789") == 0x4B  # CRC-8/SAE-J1850 check value


def test_crc_is_the_last_byte_of_every_layout_and_checked_before_decoding():
    for kind in FrameKind:
        msg = protocol.encode_stop("stop", 3) if kind is FrameKind.STOP else {
            FrameKind.STATE: lambda: protocol.encode_state(2, 0.1, -0.2, 0, 7),
            FrameKind.HEARTBEAT: lambda: protocol.encode_heartbeat(2, "operational", 7),
            FrameKind.SETPOINT: lambda: protocol.encode_setpoint(2, 0.1, 0.0, "hold", 7, CFG.limits("hip_abduction")),
        }[kind]()
        data = bytes(msg.data)
        assert data[-1] == protocol.crc8(msg.arbitration_id.to_bytes(2, "big") + data[:-1])
        assert protocol.decode(msg).kind is kind
        flipped = can.Message(arbitration_id=msg.arbitration_id, data=data[:-1] + bytes([data[-1] ^ 0x01]),
                              is_extended_id=False)
        with pytest.raises(FrameError) as err:
            protocol.decode(flipped)
        assert err.value.reason == "crc"


def test_receive_filters_pass_only_the_given_kinds():
    bus = can.Bus(interface="virtual", channel="filters", receive_own_messages=False)
    listener = can.Bus(interface="virtual", channel="filters",
                       can_filters=protocol.receive_filters(FrameKind.SETPOINT, FrameKind.STOP))
    try:
        sent = [protocol.encode_state(1, 0.0, 0.0, 0, 0), protocol.encode_heartbeat(1, "operational", 0),
                protocol.encode_setpoint(1, 0.1, 0.0, "track", 0, CFG.limits("hip_flexion")),
                protocol.encode_stop("stop", 0), can.Message(arbitration_id=0x300, data=b"\x00", is_extended_id=False)]
        for m in sent:
            bus.send(m)
        got = []
        while (m := listener.recv(timeout=0.2)) is not None:
            got.append(protocol.classify(m.arbitration_id)[0])
        assert got == [FrameKind.SETPOINT, FrameKind.STOP]
    finally:
        bus.shutdown()
        listener.shutdown()
