"""The joint-PCB protocol: the ONLY place that turns CAN frames into values and back, through the DBC.

`exo_joints.dbc` holds one message layout per frame kind at its base id; the frame id of a node's
frame is base + node id (ids and layout: docs/can_protocol.md). Every frame ends with a rolling
4-bit counter and a CRC-8 over id and data, so corrupt, repeated and lost frames are detected.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import can
import cantools

from shared.config import JointLimits
from shared.errors import ExoError
from shared.messages import RawCanFrame

DBC_FILE = "exo_joints.dbc"
COUNTER_MODULO = 16
MAX_NODE_ID = 0x7F
POSITION_RESOLUTION_RAD = 1e-4
VELOCITY_RESOLUTION_RAD_S = 1e-3


class FrameKind(enum.Enum):
    STOP = "Stop"
    SETPOINT = "Setpoint"
    STATE = "State"
    HEARTBEAT = "Heartbeat"


BASE_ID = {FrameKind.STOP: 0x000, FrameKind.SETPOINT: 0x100, FrameKind.STATE: 0x180, FrameKind.HEARTBEAT: 0x700}
SETPOINT_MODES = {"off": 0, "hold": 1, "track": 2}
MODE_NAMES = {v: k for k, v in SETPOINT_MODES.items()}
STOP_COMMANDS = {"release": 0, "stop": 1}
PCB_STATES = {"boot": 0, "operational": 1, "fault": 2, "stopped": 3}
_ENUM_SIGNALS = {
    FrameKind.SETPOINT: ("mode", set(SETPOINT_MODES.values())),
    FrameKind.STOP: ("command", set(STOP_COMMANDS.values())),
    FrameKind.HEARTBEAT: ("pcb_state", set(PCB_STATES.values())),
}


class FrameError(ExoError, ValueError):
    """A frame that is not a valid frame of this protocol; `reason` names the check that failed."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class UnsafeSetpointError(ExoError, ValueError):
    """Raised by the last line of defence: a setpoint outside the joint's limits is never encoded."""


@dataclass(frozen=True, slots=True)
class Frame:
    kind: FrameKind
    node: int  # 0 for the broadcast stop frame
    signals: dict[str, float]

    @property
    def name(self) -> str:
        return self.kind.value


@cache
def database() -> cantools.database.can.Database:
    text = resources.files("bridge_can").joinpath(DBC_FILE).read_text()
    return cantools.database.load_string(text, database_format="dbc")


@cache
def _message(kind: FrameKind) -> Any:
    message = database().get_message_by_name(kind.value)
    crc = message.get_signal_by_name("crc")
    if (crc.start, crc.length, crc.byte_order, crc.scale, crc.offset) != (8 * (message.length - 1), 8,
                                                                         "little_endian", 1, 0):
        raise ValueError(f"{DBC_FILE}: {kind.value}.crc must be the whole last byte (the CRC code relies on it)")
    return message


def frame_id(kind: FrameKind, node: int = 0) -> int:
    if kind is FrameKind.STOP:
        return BASE_ID[kind]
    if not 0 < node <= MAX_NODE_ID:
        raise ValueError(f"node id {node} outside 1..{MAX_NODE_ID}")
    return BASE_ID[kind] + node


def classify(arbitration_id: int) -> tuple[FrameKind, int] | None:
    """(kind, node) of an id of this protocol, None for foreign ids."""
    if arbitration_id == BASE_ID[FrameKind.STOP]:
        return FrameKind.STOP, 0
    for kind in (FrameKind.SETPOINT, FrameKind.STATE, FrameKind.HEARTBEAT):
        node = arbitration_id - BASE_ID[kind]
        if 0 < node <= MAX_NODE_ID:
            return kind, node
    return None


def receive_filters(*kinds: FrameKind) -> list[dict[str, Any]]:
    """python-can `can_filters` passing only `kinds` (in the kernel on socketcan)."""
    node_mask = 0x7FF & ~MAX_NODE_ID
    return [{"can_id": BASE_ID[kind], "can_mask": 0x7FF if kind is FrameKind.STOP else node_mask, "extended": False}
            for kind in kinds]


def frame_name(arbitration_id: int) -> str | None:
    found = classify(arbitration_id)
    return None if found is None else found[0].value


def _crc8_table() -> tuple[int, ...]:
    table = []
    for value in range(256):
        crc = value
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()  # one lookup per byte: the bridge checks ~5000 frames/s


def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x1D (SAE J1850), init 0xFF, final xor 0xFF."""
    crc = 0xFF
    for byte in data:
        crc = _CRC8_TABLE[crc ^ byte]
    return crc ^ 0xFF


def _crc_of(arbitration_id: int, data: bytes) -> int:
    # The crc signal sits in the last byte of every layout (checked against the DBC in _message).
    return crc8(arbitration_id.to_bytes(2, "big") + data[:-1])


def _encode(kind: FrameKind, node: int, signals: dict[str, float]) -> can.Message:
    message = _message(kind)
    arbitration_id = frame_id(kind, node)
    data = bytearray(message.encode({**signals, "crc": 0}, strict=True))
    data[-1] = _crc_of(arbitration_id, data)  # the crc signal is the whole last byte: no second encode
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def _counter(counter: int) -> int:
    return counter % COUNTER_MODULO


def quantize(value: float, resolution: float, low: float, high: float) -> float:
    """`value` on the signal's grid, rounded inwards where rounding would leave [low, high]."""
    steps = round(value / resolution)
    if steps * resolution > high:
        steps = math.floor(high / resolution)
    if steps * resolution < low:
        steps = math.ceil(low / resolution)
    return steps * resolution


def encode_setpoint(
    node: int, position_rad: float, velocity_rad_s: float, mode: str, counter: int, limits: JointLimits
) -> can.Message:
    """The setpoint frame; raises UnsafeSetpointError unless the value on the wire is inside `limits`."""
    lo, hi, vmax = limits.position_min, limits.position_max, limits.velocity_max
    if not (math.isfinite(position_rad) and math.isfinite(velocity_rad_s)):
        raise UnsafeSetpointError(f"node {node}: non-finite setpoint {position_rad!r}, {velocity_rad_s!r}")
    if not (lo <= position_rad <= hi and abs(velocity_rad_s) <= vmax):
        detail = f"{position_rad:.4f} rad, {velocity_rad_s:.3f} rad/s"
        raise UnsafeSetpointError(f"node {node}: setpoint {detail} outside limits")
    if mode not in SETPOINT_MODES:
        raise UnsafeSetpointError(f"node {node}: unknown mode {mode!r}")
    position = quantize(position_rad, POSITION_RESOLUTION_RAD, lo, hi)
    velocity = quantize(velocity_rad_s, VELOCITY_RESOLUTION_RAD_S, -vmax, vmax)
    signals = {"position": position, "velocity": velocity, "mode": SETPOINT_MODES[mode], "counter": _counter(counter)}
    return _encode(FrameKind.SETPOINT, node, signals)


def encode_state(node: int, position_rad: float, velocity_rad_s: float, status: int, counter: int) -> can.Message:
    signals = {"position": position_rad, "velocity": velocity_rad_s, "status": status, "counter": _counter(counter)}
    return _encode(FrameKind.STATE, node, signals)


def encode_heartbeat(node: int, pcb_state: str, counter: int) -> can.Message:
    return _encode(FrameKind.HEARTBEAT, node, {"pcb_state": PCB_STATES[pcb_state], "counter": _counter(counter)})


def encode_stop(command: str, counter: int) -> can.Message:
    return _encode(FrameKind.STOP, 0, {"command": STOP_COMMANDS[command], "counter": _counter(counter)})


def decode(msg: can.Message) -> Frame:
    """The frame's kind, node and physical signal values; FrameError for anything invalid."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
        raise FrameError("frame_type", f"id 0x{msg.arbitration_id:x}: error/remote/extended/FD frame")
    found = classify(msg.arbitration_id)
    if found is None:
        raise FrameError("unknown_id", f"id 0x{msg.arbitration_id:x}")
    kind, node = found
    message = _message(kind)
    data = bytes(msg.data)
    if len(data) != message.length:
        detail = f"{kind.value} id 0x{msg.arbitration_id:x}: {len(data)} bytes, {message.length} expected"
        raise FrameError("length", detail)
    if data[-1] != _crc_of(msg.arbitration_id, data):
        raise FrameError("crc", f"{kind.value} id 0x{msg.arbitration_id:x}: {data.hex()}")
    signals = message.decode(data, decode_choices=False)
    allowed = _ENUM_SIGNALS.get(kind)
    if allowed is not None and signals[allowed[0]] not in allowed[1]:
        raise FrameError("value", f"{kind.value} id 0x{msg.arbitration_id:x}: {allowed[0]}={signals[allowed[0]]}")
    return Frame(kind, node, signals)


def to_raw(msg: can.Message, t_ns: int, name: str | None) -> RawCanFrame:
    """A frame as `exo/can/rx|tx` record it (`name`: its DBC name, None for one that did not decode)."""
    return RawCanFrame(t_ns=t_ns, arbitration_id=msg.arbitration_id, data_hex=bytes(msg.data).hex(), dlc=msg.dlc,
                       is_extended=msg.is_extended_id, is_error=msg.is_error_frame, name=name)


def from_raw(frame: RawCanFrame) -> can.Message:
    """A recorded frame back as the python-can message it was."""
    return can.Message(arbitration_id=frame.arbitration_id, data=bytes.fromhex(frame.data_hex), dlc=frame.dlc,
                       is_extended_id=frame.is_extended, is_error_frame=frame.is_error, timestamp=frame.t_ns / 1e9)
