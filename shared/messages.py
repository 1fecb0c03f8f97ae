"""Typed messages: one definition gives the Zenoh payload (JSON), its validation and the MCAP JSON Schema.

Every message carries `stamp_ns` (CLOCK_MONOTONIC of the sender, comparable between processes of one
host), `source` (the sending process) and `seq` (per publisher, from 0). Units are SI and in the names.
Non-finite floats encode as JSON `null` and therefore fail validation on receipt: NaN never crosses
the wire as a number.
"""

from __future__ import annotations

import functools
import time
from typing import Annotated, Any, ClassVar, Literal, get_args

import msgspec

from shared.errors import ExoError
from shared.keys import JointName, Leg, matches

Finite = Annotated[float, msgspec.Meta(description="finite float")]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0)]
Phase = Annotated[float, msgspec.Meta(ge=0.0, lt=1.0, description="gait phase, fraction of the cycle")]

# Status flags of a joint PCB (bit positions are those of the DBC signal `status`).
STATUS_OK = 0
STATUS_OVERCURRENT = 1 << 0
STATUS_OVERTEMPERATURE = 1 << 1
STATUS_ENCODER_FAULT = 1 << 2
STATUS_LIMIT_SWITCH = 1 << 3
STATUS_DRIVER_FAULT = 1 << 4
STATUS_HOLDING = 1 << 5  # informational: the PCB holds its position
STATUS_FAULT_MASK = STATUS_OVERCURRENT | STATUS_OVERTEMPERATURE | STATUS_ENCODER_FAULT | STATUS_DRIVER_FAULT


# How a message type travels (`shared/node.py` maps it onto Zenoh's quality of service):
# "stream": a newer sample supersedes an older one; under congestion drop rather than stall the
#   publisher (a control loop must never block on the network). "control": a stream at the highest
#   priority (the setpoints). "event": must arrive; the publisher blocks until it is sent.
#   "urgent": an event that must not wait behind others (faults, pilot commands): highest priority,
#   unbatched (`express`).
Delivery = Literal["stream", "control", "event", "urgent"]


class Message(msgspec.Struct, kw_only=True, forbid_unknown_fields=True, omit_defaults=False):
    """Fields every message carries."""

    delivery: ClassVar[Delivery] = "event"
    stamp_ns: Annotated[int, msgspec.Meta(ge=0, description="sender's CLOCK_MONOTONIC, ns")]
    source: Annotated[str, msgspec.Meta(min_length=1, max_length=64)]
    seq: Annotated[int, msgspec.Meta(ge=0)]


class JointState(Message):
    delivery: ClassVar[Delivery] = "stream"
    leg: Leg
    joint: JointName
    position_rad: Finite
    velocity_rad_s: Finite
    status: Annotated[int, msgspec.Meta(ge=0, le=255)] = STATUS_OK
    counter: Annotated[int, msgspec.Meta(ge=0, le=15)] = 0


SetpointMode = Literal["track", "hold", "off"]


class JointSetpoint(Message):
    delivery: ClassVar[Delivery] = "control"
    leg: Leg
    joint: JointName
    position_rad: Finite
    velocity_rad_s: Finite
    mode: SetpointMode = "track"
    # `input_stamp_ns` of the phase estimate this setpoint used (see GaitPhase).
    input_stamp_ns: int | None = None


Sex = Literal["F", "M"]


class PilotProfile(Message):
    delivery: ClassVar[Delivery] = "event"
    age_years: Annotated[float, msgspec.Meta(ge=5.0, le=100.0)]
    sex: Sex
    height_m: Annotated[float, msgspec.Meta(ge=1.0, le=2.3)]
    mass_kg: Annotated[float, msgspec.Meta(ge=20.0, le=200.0)]


# stand / stop: to the upright standing pose; hold: freeze where commanded; estop: the drives stop, latched.
WalkMode = Literal["stand", "walk", "stop", "hold", "estop"]


class WalkCommand(Message):
    delivery: ClassVar[Delivery] = "urgent"
    mode: WalkMode
    speed_m_s: Annotated[float, msgspec.Meta(ge=0.0, le=3.0)] = 0.0


class GaitPhase(Message):
    delivery: ClassVar[Delivery] = "stream"
    leg: Leg
    phase: Phase
    uncertainty: NonNegative
    valid: bool
    cycle: Annotated[int, msgspec.Meta(ge=0, description="completed cycles since start")] = 0
    last_cycle_s: Annotated[float, msgspec.Meta(ge=0.0)] | None = None
    # `stamp_ns` of the joint sample this estimate came from (its arrival at the bridge): end-to-end
    # latency is measured along this causal chain, CAN frame → phase → setpoint.
    input_stamp_ns: int | None = None
    # Where this phase's 0 % lies after the models' own (their training tables' heel strike), as a
    # fraction of a cycle: a phase model re-referenced to a site's gait events (docs/phase.md, the
    # phase convention). A consumer in the models' convention (the trajectory) subtracts it.
    phase_offset: Annotated[float, msgspec.Meta(ge=-0.5, le=0.5)] = 0.0


class GaitPeriod(Message):
    delivery: ClassVar[Delivery] = "event"
    period_s: Annotated[float, msgspec.Meta(gt=0.0)]
    std_s: NonNegative
    prior_s: Annotated[float, msgspec.Meta(gt=0.0)]
    prior_std_s: NonNegative
    speed_m_s: Annotated[float, msgspec.Meta(ge=0.0)]
    adapted_cycles: Annotated[int, msgspec.Meta(ge=0)] = 0
    extrapolated: bool = False


class Trajectory(Message):
    """One joint's reference over one gait cycle, sampled on a uniform phase grid [0, 1]."""

    delivery: ClassVar[Delivery] = "event"
    leg: Leg
    joint: JointName
    knot_phase: list[Finite]
    knot_angle_rad: list[Finite]
    phase: list[Finite]
    position_rad: list[Finite]
    velocity_rad_s: list[Finite]
    period_s: Annotated[float, msgspec.Meta(gt=0.0)]
    speed_m_s: Annotated[float, msgspec.Meta(ge=0.0)]
    cycle: Annotated[int, msgspec.Meta(ge=0)] = 0
    fallback: bool = False
    repaired: bool = False
    # the offset of the joint's last cycle against the population the cycle was conditioned on (None:
    # none known yet, e.g. the first cycles after a start): `services/trajectory/anchor.py`
    last_cycle_offset_rad: Finite | None = None


ServiceState = Literal["starting", "ok", "degraded", "fault", "stopping"]


class Health(Message):
    delivery: ClassVar[Delivery] = "event"
    service: str
    state: ServiceState
    uptime_s: NonNegative
    rate_hz: dict[str, NonNegative] = {}
    latency_us: dict[str, NonNegative] = {}
    counters: dict[str, int] = {}
    # Since the previous health message: each time the service's core ran a tick `STALL_NS` or more
    # after it was due, (due, ran) in CLOCK_MONOTONIC ns. The process could not run meanwhile (a
    # loaded machine): `exo replay --offline` holds the re-run core still over the same windows.
    stalls_ns: list[tuple[int, int]] = []


Severity = Literal["info", "warning", "hold", "stop"]
SEVERITY_RANK: dict[str, int] = {name: rank for rank, name in enumerate(get_args(Severity))}  # stop the highest


class Fault(Message):
    """A safety-relevant event. Severity decides the reaction: log, hold the leg/joint, stop all."""

    delivery: ClassVar[Delivery] = "urgent"
    service: str
    code: str
    severity: Severity
    message: str
    active: bool = True
    leg: Leg | None = None
    joint: JointName | None = None


class RawCanFrame(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """One frame as it was on the bus (inside a `CanFrames` batch)."""

    t_ns: Annotated[int, msgspec.Meta(ge=0, description="CLOCK_MONOTONIC when the bridge saw it")]
    arbitration_id: Annotated[int, msgspec.Meta(ge=0, le=0x1FFFFFFF)]
    data_hex: Annotated[str, msgspec.Meta(max_length=128, pattern="^[0-9a-f]*$")]
    dlc: Annotated[int, msgspec.Meta(ge=0, le=64)]
    is_extended: bool = False
    is_error: bool = False
    name: str | None = None


class CanFrames(Message):
    """Every raw frame of one direction, batched per bridge watchdog cycle (10 ms).

    Batching keeps all frames in the recording at ~100 messages/s instead of ~4000: one message
    per frame would cost the router, the recorder and the bridge more CPU than the control loop."""

    delivery: ClassVar[Delivery] = "stream"
    frames: list[RawCanFrame]
    dropped: Annotated[int, msgspec.Meta(ge=0, description="frames left out since the last batch")] = 0


@functools.cache  # at first use: the table's rows may name types of modules that import this one
def key_patterns() -> tuple[tuple[str, type[Message]], ...]:
    """(key pattern, type) of every typed output the process table declares (shared/processes.py);
    patterns do not overlap. This module's own types are named `shared.messages:Class`; a service's
    own message type is imported from its module."""
    import importlib

    from shared.processes import outputs

    found = []
    for o in outputs():
        if o.message is not None:
            module, cls = o.message.split(":")
            found.append((o.key, globals()[cls] if module == __name__ else
                          getattr(importlib.import_module(module), cls)))
    return tuple(found)


def message_type(key: str) -> type[Message] | None:
    """The message type carried on `key`, or None for keys outside the contract."""
    for pattern, cls in key_patterns():
        if matches(pattern, key):
            return cls
    return None


def now_ns() -> int:
    return time.monotonic_ns()


_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


class PayloadError(ExoError, ValueError):
    """A payload that is not valid JSON or violates its message schema."""


def decode(cls: type[Message], payload: bytes) -> Any:
    decoder = _decoders.get(cls)
    if decoder is None:
        decoder = _decoders[cls] = msgspec.json.Decoder(cls)
    try:
        return decoder.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise PayloadError(f"{cls.__name__}: {exc}") from exc


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A self-contained JSON Schema (draft 2020-12) for `cls`, with the object at the top level."""
    ref_schema = msgspec.json.schema(cls)
    defs = ref_schema.get("$defs", {})
    top = dict(defs[cls.__name__])
    top["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    if len(defs) > 1:
        top["$defs"] = {name: d for name, d in defs.items() if name != cls.__name__}
    return top
