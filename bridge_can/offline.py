"""The bridge core in the `ServiceCore` shape, for `exo replay --offline`: recorded frames
(`exo/can/rx`, one frame per input at the time the bridge saw it), setpoints and commands in, the
frames it sends (`exo/can/tx`, batched per watchdog tick as the live bridge records them), joint
states and faults out. Every frame is taken as sent: the bus here is the recording."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from bridge_can import protocol
from bridge_can.core import WATCHDOG_HZ, Action, BridgeCore, Publish, Report, Send
from shared import keys
from shared.config import Config
from shared.keys import JointName, Leg
from shared.messages import CanFrames, JointSetpoint, Message, RawCanFrame, WalkCommand
from shared.service import Output


def one_per_frame(key: str, msg: Message) -> Iterator[tuple[int, str, RawCanFrame]]:
    """A recorded `exo/can/rx` batch as one input per frame, at the time the bridge saw it."""
    assert isinstance(msg, CanFrames)
    for frame in msg.frames:
        yield frame.t_ns, key, frame


class OfflineBridge:
    name = "bridge"
    inputs = (keys.CAN_RX, keys.ALL_JOINT_SETPOINTS, keys.PILOT_COMMAND)
    tick_hz = WATCHDOG_HZ

    def __init__(self, cfg: Config, started_ns: int,
                 offsets_rad: dict[tuple[Leg, JointName], float] | None = None) -> None:
        self.core = BridgeCore(cfg, started_ns, offsets_rad)
        self._tx: list[RawCanFrame] = []

    def handle(self, key: str, msg: Message | RawCanFrame, t_ns: int) -> list[Output]:
        if isinstance(msg, RawCanFrame):  # one frame of `exo/can/rx` (`one_per_frame`)
            return self._outputs(self.core.on_frame(protocol.from_raw(msg), t_ns)[0], t_ns)
        if isinstance(msg, CanFrames):
            return [out for frame in msg.frames for out in self.handle(key, frame, t_ns)]  # a whole batch
        if isinstance(msg, JointSetpoint):
            return self._outputs(self.core.on_setpoint(msg, key, t_ns), t_ns)
        if isinstance(msg, WalkCommand):
            return self._outputs(self.core.on_command(msg, t_ns), t_ns)
        return []

    def tick(self, t_ns: int) -> list[Output]:
        out = self._outputs(self.core.tick(t_ns), t_ns)
        if self._tx:
            out.append((keys.CAN_TX, {"frames": self._tx, "dropped": 0}))
            self._tx = []
        return out

    def _outputs(self, actions: Iterable[Action], t_ns: int) -> list[Output]:
        out: list[Output] = []
        for action in actions:
            if isinstance(action, Send):
                self.core.sent(action, t_ns)
                frame = action.frame
                self._tx.append(protocol.to_raw(frame, t_ns, protocol.frame_name(frame.arbitration_id)))
            elif isinstance(action, Publish):  # a joint state, stamped with its frame's arrival: now
                out.append((action.key, {k: v for k, v in action.fields.items() if k != "stamp_ns"}))
            elif isinstance(action, Report):
                out.append((keys.FAULT, {"service": self.name, "code": action.code, "severity": action.severity,
                                         "message": action.message, "active": action.active, "leg": action.leg,
                                         "joint": action.joint}))
        return out

    def health(self) -> dict[str, Any]:
        return self.core.health()
