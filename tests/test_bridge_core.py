"""The bridge's decisions as deterministic unit tests: no bus, no router, no wall clock (issue 21).
The same behaviour through a real bus and real processes is `tests/test_bridge.py`."""

from __future__ import annotations

import math

import pytest

from bridge_can import protocol
from bridge_can.core import STARTUP_GRACE_NS, STOP_REPEAT_NS, BridgeCore, Publish, Report, Send
from bridge_can.protocol import FrameKind
from shared import keys
from shared.config import load_config
from shared.messages import JointSetpoint, WalkCommand

MS = 1_000_000
T0 = 50_000 * MS
LEG, JOINT = "left", "knee_flexion"


@pytest.fixture
def cfg():
    return load_config(environ={})


class Pcbs:
    """Drives a core like six healthy PCBs: state and heartbeat frames; executes every send."""

    def __init__(self, core: BridgeCore, t_ns: int = T0) -> None:
        self.core, self.t = core, t_ns
        self.counters = {lj: 0 for lj in keys.ALL_JOINTS}
        self.position = dict.fromkeys(keys.ALL_JOINTS, 0.3)
        self.sent: list[Send] = []
        self.reports: list[Report] = []
        self.published: list[Publish] = []

    def run(self, actions) -> list:
        for a in actions:
            if isinstance(a, Send):
                self.core.sent(a, self.t)
                self.sent.append(a)
            elif isinstance(a, Report):
                self.reports.append(a)
            else:
                self.published.append(a)
        return list(actions)

    def frames(self, joints=keys.ALL_JOINTS, heartbeat: bool = True) -> None:
        for lj in joints:
            node = self.core.channels[lj].node
            state = protocol.encode_state(node, self.position[lj], 0.0, 0, self.counters[lj])
            self.counters[lj] = (self.counters[lj] + 1) % protocol.COUNTER_MODULO
            self.run(self.core.on_frame(state, self.t)[0])
            if heartbeat:
                self.run(self.core.on_frame(protocol.encode_heartbeat(node, "operational", 0), self.t)[0])

    def step(self, ms: float = 10.0, **frames) -> None:
        self.t += int(ms * MS)
        self.frames(**frames)
        self.run(self.core.tick(self.t))

    def setpoint(self, position: float, mode: str = "track", leg=LEG, joint=JOINT, stamp_ns: int | None = None):
        sp = JointSetpoint(stamp_ns=self.t if stamp_ns is None else stamp_ns, source="test", seq=0, leg=leg,
                           joint=joint, position_rad=position, velocity_rad_s=0.0, mode=mode)
        return self.run(self.core.on_setpoint(sp, keys.joint_setpoint(leg, joint), self.t))

    def command(self, mode: str):
        return self.run(self.core.on_command(WalkCommand(stamp_ns=self.t, source="test", seq=0, mode=mode), self.t))

    def frames_to(self, lj, since: int = 0) -> list[tuple[str, float]]:
        node = self.core.channels[lj].node
        out = []
        for s in self.sent[since:]:
            frame = protocol.decode(s.frame)
            if frame.kind is FrameKind.SETPOINT and frame.node == node:
                out.append((protocol.MODE_NAMES[int(frame.signals["mode"])], frame.signals["position"]))
        return out

    def codes(self, active: bool = True) -> list[str]:
        return [r.code for r in self.reports if r.active == active]


def healthy(cfg) -> Pcbs:
    rig = Pcbs(BridgeCore(cfg, T0))
    for _ in range(5):
        rig.step()
    return rig


def test_states_go_out_in_the_models_frame_with_the_frame_arrival_as_stamp(cfg):
    offsets = {(LEG, JOINT): math.radians(2.0)}
    rig = Pcbs(BridgeCore(cfg, T0, offsets))
    rig.frames(joints=[(LEG, JOINT)])
    (state,) = [p for p in rig.published if p.key == keys.joint_state(LEG, JOINT)]
    assert state.fields["stamp_ns"] == T0
    assert state.fields["position_rad"] == pytest.approx(0.3 - math.radians(2.0), abs=2e-4)


def test_a_setpoint_goes_out_encoder_frame_and_step_limited_from_the_last_commanded(cfg):
    rig = healthy(cfg)
    offset = math.radians(1.0)
    rig.core.channels[(LEG, JOINT)].offset_rad = offset
    n = len(rig.sent)
    rig.setpoint(0.3)
    assert rig.frames_to((LEG, JOINT), n) == [("track", pytest.approx(0.3 + offset, abs=2e-4))]
    rig.t += 5 * MS
    rig.setpoint(1.5)  # far from the last commanded: limited to the velocity bound over 5 ms
    (_mode, pos), = rig.frames_to((LEG, JOINT), n + 1)
    lim = cfg.limits(JOINT)
    assert 0.3 + offset < pos <= 0.3 + offset + lim.velocity_max * 0.010 + 2e-4
    assert "setpoint_step_limited" in rig.codes()


def test_a_late_setpoint_and_the_next_on_time_one_are_both_sent_whole_at_100_hz():
    """Setpoints computed 10 ms apart for a knee extending at 6.8 rad/s (3.9 deg a frame, more than
    max_step_deg): the first reaches the bridge 8 ms late, the next on time, 2 ms after it. Both steps
    are the trajectory's own; neither is limited. A pause longer than the step window still is."""
    cfg = load_config(overrides={"rates.control_hz": 100.0}, environ={})
    rig = healthy(cfg)
    step = 6.8 * 0.010
    rig.setpoint(0.3)
    n = len(rig.sent)
    computed = rig.t
    rig.t += 18 * MS  # computed 10 ms after the last, arrives 8 ms late
    rig.setpoint(0.3 - step, stamp_ns=computed + 10 * MS)
    rig.t += 2 * MS  # computed 10 ms after that, on time
    rig.setpoint(0.3 - 2 * step, stamp_ns=computed + 20 * MS)
    assert [p for _m, p in rig.frames_to((LEG, JOINT), n)] == [pytest.approx(0.3 - step, abs=2e-4),
                                                              pytest.approx(0.3 - 2 * step, abs=2e-4)]
    assert "setpoint_step_limited" not in rig.codes()
    rig.t += 500 * MS  # a pause: the next step is bounded by the window (two periods), not the pause
    rig.setpoint(1.5, stamp_ns=rig.t)
    (_mode, pos), = rig.frames_to((LEG, JOINT), n + 2)
    lim = cfg.limits(JOINT)
    assert pos == pytest.approx(0.3 - 2 * step + lim.velocity_max * 0.020, abs=2e-4)
    assert "setpoint_step_limited" in rig.codes()


def test_a_setpoint_on_another_joints_key_is_counted_and_never_sent(cfg):
    rig = healthy(cfg)
    n = len(rig.sent)
    sp = JointSetpoint(stamp_ns=rig.t, source="test", seq=0, leg=LEG, joint=JOINT, position_rad=0.3, velocity_rad_s=0.0)
    assert rig.core.on_setpoint(sp, keys.joint_setpoint(LEG, "hip_flexion"), rig.t) == []
    assert rig.core.counters["wrong_key"] == 1 and len(rig.sent) == n


def test_estop_latches_stops_repeats_and_only_a_stand_releases_into_holds(cfg):
    rig = healthy(cfg)
    rig.setpoint(0.3)
    rig.command("estop")
    stops = [protocol.decode(s.frame) for s in rig.sent if s.kind == "stop"]
    assert [protocol.STOP_COMMANDS["stop"]] == [int(f.signals["command"]) for f in stops]
    assert "estop" in rig.codes()
    n = len(rig.sent)
    rig.t += 5 * MS
    rig.setpoint(0.3)
    rig.command("walk")
    assert len(rig.sent) == n, "nothing but stops while latched"
    assert rig.core.counters["suppressed"] == 1 and rig.core.counters["estop_ignored_commands"] == 1
    for _ in range(int(STOP_REPEAT_NS / (10 * MS)) + 1):
        rig.step()
    assert {s.kind for s in rig.sent[n:]} == {"stop"}, "the latched stop is repeated, nothing else"
    n = len(rig.sent)
    rig.command("stand")
    assert protocol.decode(rig.sent[n].frame).signals["command"] == protocol.STOP_COMMANDS["release"]
    assert "estop" in rig.codes(active=False)
    rig.step()
    assert {m for m, _p in rig.frames_to((LEG, JOINT), n)} == {"hold"}, "released into holds where measured"


def test_a_silent_pcb_holds_its_whole_leg_until_it_speaks_again(cfg):
    rig = healthy(cfg)
    silent = (LEG, "hip_abduction")
    others = [lj for lj in keys.ALL_JOINTS if lj != silent]
    timeout_ms = cfg.bridge.heartbeat_timeout_ms
    for _ in range(int(timeout_ms / 10) + 2):
        rig.step(joints=others)
        rig.setpoint(0.3)
    assert rig.codes().count("pcb_silent") == 1
    assert rig.core.leg_held(LEG) and not rig.core.leg_held("right")
    n = len(rig.sent)
    rig.t += 5 * MS
    rig.setpoint(0.3)
    assert rig.core.counters["suppressed"] >= 1 and not rig.frames_to((LEG, JOINT), n)
    rig.step()  # it speaks again
    assert "pcb_silent" in rig.codes(active=False) and not rig.core.leg_held(LEG)


def test_a_wrong_counter_raises_a_counter_error_that_clears_after_a_quiet_timeout(cfg):
    rig = healthy(cfg)
    rig.counters[(LEG, JOINT)] += 3  # three frames lost
    rig.step()
    assert rig.codes() == ["counter_error"]
    assert rig.core.leg_held(LEG)
    for _ in range(int(cfg.bridge.heartbeat_timeout_ms / 10) + 2):
        rig.step()
    assert rig.codes(active=False) == ["counter_error"] and not rig.core.leg_held(LEG)


def test_no_setpoint_for_the_timeout_holds_and_resumption_clears_it(cfg):
    rig = healthy(cfg)
    rig.setpoint(0.3)
    n = len(rig.sent)
    for _ in range(int(cfg.bridge.setpoint_timeout_ms / 10) + 2):
        rig.step()
    assert rig.codes() == ["setpoint_timeout"]
    assert rig.frames_to((LEG, JOINT), n)[-1][0] == "hold"
    rig.setpoint(0.3)
    assert "setpoint_timeout" in rig.codes(active=False)


def test_a_stream_that_ends_on_a_hold_ended_on_purpose(cfg):
    rig = healthy(cfg)
    rig.setpoint(0.3, mode="hold")
    for _ in range(int(cfg.bridge.setpoint_timeout_ms / 10) + 2):
        rig.step()
    assert "setpoint_timeout" not in rig.codes() and rig.core.counters["setpoint_streams_ended"] >= 1


def test_a_pcb_gets_the_startup_grace_before_it_counts_as_silent(cfg):
    rig = Pcbs(BridgeCore(cfg, T0))
    rig.t += STARTUP_GRACE_NS - 20 * MS
    rig.run(rig.core.tick(rig.t))
    assert "pcb_silent" not in rig.codes()
    rig.t += 40 * MS
    rig.run(rig.core.tick(rig.t))
    assert rig.codes().count("pcb_silent") == 6


def test_counters_advance_only_with_frames_that_reached_the_bus(cfg):
    rig = healthy(cfg)
    ch = rig.core.channels[(LEG, JOINT)]
    before = ch.tx_counter
    sp = JointSetpoint(stamp_ns=rig.t, source="test", seq=0, leg=LEG, joint=JOINT, position_rad=0.3, velocity_rad_s=0.0)
    (send,) = [a for a in rig.core.on_setpoint(sp, keys.joint_setpoint(LEG, JOINT), rig.t) if isinstance(a, Send)]
    assert ch.tx_counter == before, "not sent yet"
    rig.core.sent(send, rig.t)
    assert ch.tx_counter == (before + 1) % protocol.COUNTER_MODULO and ch.last_commanded_rad == send.position_rad


def test_the_same_inputs_give_the_same_actions(cfg):
    def script() -> list:
        rig = healthy(cfg)
        for i in range(30):
            rig.step(joints=keys.ALL_JOINTS if i % 7 else keys.ALL_JOINTS[1:])
            rig.setpoint(0.3 + 0.002 * i)
            if i == 20:
                rig.command("estop")
        return [(s.kind, bytes(s.frame.data), s.frame.arbitration_id) for s in rig.sent] + rig.reports

    assert script() == script()
