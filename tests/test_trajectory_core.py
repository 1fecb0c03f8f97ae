"""TrajectoryCore driven directly with messages (no Zenoh, given clock), and the real process:
`exo service trajectory` with a real router, fed profile/command/period/phase/states."""

from __future__ import annotations

import math
import subprocess
import time

import numpy as np
import pytest
from conftest import exo_cmd, run_exo, set_args
from helpers.trajectory_fixture import SHAPES, build_artifact

from services.trajectory.core import TrajectoryCore
from services.trajectory.keypoints import KeypointSpline
from services.trajectory.safety import target
from shared import keys
from shared.artifact import ModelLoadError, save_artifact
from shared.config import load_config
from shared.keys import ALL_JOINTS, JOINTS, LEGS
from shared.messages import (
    Fault,
    GaitPeriod,
    GaitPhase,
    JointSetpoint,
    JointState,
    PilotProfile,
    Trajectory,
    WalkCommand,
    encode,
)
from shared.pose import standing_rad

MS = 1_000_000
PERIOD = 1.2


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("trajectory_model")
    build_artifact(d, load_config(environ={}))
    return d


def header(t_ns: int) -> dict:
    return {"stamp_ns": t_ns, "source": "test", "seq": 0}


class Rig:
    """Feeds a core the inputs of a walking pilot; positions follow the synthetic shapes."""

    def __init__(self, core: TrajectoryCore) -> None:
        self.core = core
        self.t = 10_000 * MS
        self.phase = {leg: 0.1 if leg == "left" else 0.6 for leg in LEGS}
        self.cycle = {leg: 0 for leg in LEGS}
        self.valid = True  # what the phase messages say (False: a standing pilot, the estimator not locked)
        self.velocity = 0.0  # what the joint states say, rad/s
        self.phase_offset = 0.0  # a phase model re-referenced to a site's events (GaitPhase.phase_offset)
        self.offset_deg: dict[str, float] = {}  # a constant offset of the encoders, per joint
        self.outputs: list[tuple[int, str, dict]] = []

    def send(self, key: str, msg) -> None:
        for k, f in self.core.handle(key, msg, self.t):
            self.outputs.append((self.t, k, f))

    def angle(self, joint: str, phase: float) -> float:
        x, y = zip(*SHAPES[joint], strict=True)
        return math.radians(float(np.interp(phase, x, y)) + self.offset_deg.get(joint, 0.0))

    def measured(self, leg: str, joint: str) -> float:
        """What the joint's state says: the shape at the leg's phase."""
        return self.angle(joint, self.phase[leg])

    def start(self, mode: str = "walk", speed: float = 0.8) -> None:
        self.send(keys.PILOT_PROFILE, PilotProfile(**header(self.t), age_years=30, sex="F", height_m=1.7, mass_kg=62))
        self.send(keys.GAIT_PERIOD, GaitPeriod(**header(self.t), period_s=PERIOD, std_s=0.05, prior_s=PERIOD,
                                               prior_std_s=0.05, speed_m_s=speed))
        self.send(keys.PILOT_COMMAND, WalkCommand(**header(self.t), mode=mode, speed_m_s=speed))

    def stand_then_walk(self, speed: float = 0.8) -> tuple[dict, dict]:
        """A standing pilot (the estimator not locked) told to walk: the holds, then the first step's setpoints."""
        self.valid = False
        self.start(mode="stand")
        self.feed()
        hold = setpoints(self.step())
        self.send(keys.PILOT_COMMAND, WalkCommand(**header(self.t), mode="walk", speed_m_s=speed))
        return hold, setpoints(self.step())

    def feed(self, states: bool = True, phases: bool = True, legs=LEGS, silent=()) -> None:
        for leg in legs:
            if states:
                for joint in (j for j in JOINTS if (leg, j) not in silent):
                    self.send(keys.joint_state(leg, joint), JointState(
                        **header(self.t), leg=leg, joint=joint, position_rad=self.measured(leg, joint),
                        velocity_rad_s=self.velocity))
            if phases:
                self.send(keys.gait_phase(leg), GaitPhase(
                    **header(self.t), leg=leg, phase=(self.phase[leg] + self.phase_offset) % 1.0, uncertainty=0.01,
                    valid=self.valid, cycle=self.cycle[leg], phase_offset=self.phase_offset))

    def step(self, dt_ms: float = 5.0, **feed) -> list[tuple[str, dict]]:
        self.t += int(dt_ms * MS)
        for leg in LEGS:
            p = self.phase[leg] + dt_ms / 1000 / PERIOD
            self.cycle[leg] += p >= 1.0
            self.phase[leg] = p % 1.0
        first = len(self.outputs)
        self.feed(**feed)  # setpoints go out on the first phase sample past each deadline ...
        for k, f in self.core.tick(self.t):  # ... or from the timer when none met it
            self.outputs.append((self.t, k, f))
        out = [(k, f) for _t, k, f in self.outputs[first:]]
        for k, f in out:
            if k.endswith("/setpoint"):
                JointSetpoint(**header(self.t), **f)  # every output is a valid message
        return out


def walking(model_dir, steps: int = 0) -> tuple[TrajectoryCore, Rig, dict[str, dict]]:
    """A core told to walk, fed every input, after `steps` control steps: (core, rig, the last step's setpoints)."""
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = Rig(core)
    rig.start()
    rig.feed()
    last: dict[str, dict] = {}
    for _ in range(steps):
        last = setpoints(rig.step())
    return core, rig, last


def setpoints(out) -> dict[str, dict]:
    return {k: f for k, f in out if k.endswith("/setpoint")}


def within_limits(core: TrajectoryCore, out) -> bool:
    for f in setpoints(out).values():
        lim = core.limits[f["joint"]]
        inside = lim.position_min <= f["position_rad"] <= lim.position_max
        if not (inside and abs(f["velocity_rad_s"]) <= lim.velocity_max):
            return False
    return True


def test_missing_or_incomplete_artifact_is_refused(tmp_path, model_dir):
    cfg = load_config(environ={})
    with pytest.raises(ModelLoadError, match="missing"):
        TrajectoryCore(cfg, tmp_path)
    from services.trajectory.generator import FORMAT_VERSION, KIND
    from shared.artifact import load_artifact

    payload, _ = load_artifact(model_dir / cfg.models.trajectory, KIND, FORMAT_VERSION)
    del payload["joints"]["hip_abduction"]
    save_artifact(tmp_path / cfg.models.trajectory, KIND, FORMAT_VERSION, payload, {})
    with pytest.raises(ModelLoadError, match="lacks"):
        TrajectoryCore(cfg, tmp_path)


def test_stand_holds_the_pose_and_estop_stops_streaming(model_dir):
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = Rig(core)
    rig.start(mode="stand")
    rig.feed()
    out = setpoints(rig.step())
    assert len(out) == 6
    for leg, joint in ALL_JOINTS:
        f = out[keys.joint_setpoint(leg, joint)]
        assert f["mode"] == "hold" and f["velocity_rad_s"] == 0.0
    held = out[keys.joint_setpoint("left", "knee_flexion")]["position_rad"]
    for _ in range(20):  # the joint moves, the hold stays where it was latched
        out = setpoints(rig.step())
    assert out[keys.joint_setpoint("left", "knee_flexion")]["position_rad"] == held
    assert not any(k.startswith("exo/trajectory") for _, k, _ in rig.outputs), "no cycle generated while standing"
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="estop"))
    assert rig.step() == [] and rig.step() == []


def test_walk_generates_trajectories_streams_tracking_setpoints_without_a_jump(model_dir):
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rig = Rig(core)
    rig.start(mode="stand")
    rig.feed()
    hold = setpoints(rig.step())
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    first = setpoints(rig.step())
    trajectories = {k: f for _, k, f in rig.outputs if k.startswith("exo/trajectory")}
    assert set(trajectories) == {keys.trajectory(leg, j) for leg, j in ALL_JOINTS}
    for f in trajectories.values():
        Trajectory(**header(0), **f)
        assert len(f["position_rad"]) == cfg.trajectory.samples
    for key, f in first.items():
        assert f["mode"] == "track"
        assert abs(f["position_rad"] - hold[key]["position_rad"]) < math.radians(1.0), "walking must start smoothly"
    prev = first
    for _ in range(400):  # 2 s: blends settle, cycles roll over
        out = setpoints(rig.step())
        assert within_limits(core, [(k, f) for k, f in out.items()])
        for key, f in out.items():
            step = abs(f["position_rad"] - prev[key]["position_rad"])
            assert step < core.limits[f["joint"]].velocity_max * 0.005 * 1.5 + 1e-9, "setpoint jumped"
        prev = out
    regenerated = [k for t, k, _ in rig.outputs if k == keys.trajectory("left", "knee_flexion")]
    assert len(regenerated) >= 2, "a new cycle must regenerate the trajectory"
    assert core.counters["generated"] >= 12


def test_setpoint_is_the_trajectory_at_extrapolated_phase_plus_lookahead(model_dir):
    core, rig, _ = walking(model_dir, 220)  # 1.1 s: past the blend of the right leg's new cycle at 0.48 s
    cfg = core.cfg
    key = keys.trajectory("right", "hip_flexion")
    traj = [f for _, k, f in rig.outputs if k == key][-1]
    spline = KeypointSpline(np.column_stack([traj["knot_phase"], traj["knot_angle_rad"]]))
    phase_msg_t, phase_msg = rig.t, rig.phase["right"]
    rig.t += 8 * MS  # no new phase: past the deadline + half a period the timer extrapolates with the period
    out = setpoints(core.tick(rig.t))
    expected = (phase_msg + 0.008 / PERIOD + cfg.trajectory.lookahead_s / PERIOD) % 1.0
    f = out[keys.joint_setpoint("right", "hip_flexion")]
    assert rig.t - phase_msg_t == 8 * MS
    assert f["position_rad"] == pytest.approx(float(spline(expected)), abs=1e-9)
    assert f["velocity_rad_s"] == pytest.approx(float(spline.derivative(expected)) / PERIOD, abs=1e-9)


def test_phase_is_extrapolated_and_aged_from_its_input_sample(model_dir):
    """A phase published 12 ms after its knee sample arrived is the phase of that arrival: it is
    extrapolated from there (no lag by the phase service's latency) and its age counts from there."""
    core, rig, _ = walking(model_dir, 220)
    cfg = core.cfg
    rig.t += 20 * MS  # the rig's last sample was measured before this one (an older one is ignored)
    measured_at = rig.t - 12 * MS
    phase = 0.4
    core.handle(keys.gait_phase("right"), GaitPhase(
        **header(rig.t), leg="right", phase=phase, uncertainty=0.01, valid=True, cycle=rig.cycle["right"],
        input_stamp_ns=measured_at), rig.t)
    assert core._estimate_now("right", rig.t) == pytest.approx((phase + 0.012 / PERIOD) % 1.0, abs=1e-12)
    stale_at = measured_at + int(cfg.trajectory.stale_after_ms * MS) + MS  # 39 ms after it was published
    assert core._estimate_now("right", stale_at) is None and core._phase_now("right", stale_at) is None


SAMPLE_SPACINGS_MS = {
    "bridge_grid": [6, 4],  # the bridge's 200 Hz state grid over 500 Hz PCB frames
    "slow_clock": [5.025],  # PCBs 0.5 % slow: 199 Hz
    "fast_clock": [4.975],  # 0.5 % fast: 201 Hz
}
EXPECTED_RATE_HZ = {"bridge_grid": 200.0, "slow_clock": 1000 / 5.025, "fast_clock": 200.0}


@pytest.mark.parametrize("spacing", list(SAMPLE_SPACINGS_MS))
@pytest.mark.parametrize("offset_ms", [0.5, 2.0, 3.5, 4.9])
def test_setpoints_go_out_on_fresh_phase_samples_at_the_control_rate(model_dir, offset_ms, spacing):
    """Whatever the phase samples' offset to the control grid, each slot sends the setpoints of a fresh
    sample (not a timer re-send of one several ms old), never two sends back to back, at the control
    rate (or the samples' rate where the PCBs run slower, never faster)."""
    core, rig, _ = walking(model_dir)
    t0 = rig.t
    pattern = SAMPLE_SPACINGS_MS[spacing]
    samples = t0 + int(offset_ms * MS) + np.cumsum(np.tile(pattern, 400 // len(pattern))) * MS  # 2 s
    timer = t0 + np.arange(1, 801) * 5 * MS // 2  # the service's tick at twice the control rate
    timer = timer[timer <= samples[-1]]  # while samples come
    events = sorted([(int(t), "sample") for t in samples] + [(int(t), "tick") for t in timer])
    ages_ms, first = [], len(rig.outputs)
    last_sample = t0
    for t, kind in events:
        dt_ms = (t - rig.t) / MS
        rig.t = t
        for leg in LEGS:
            p = rig.phase[leg] + dt_ms / 1000 / PERIOD
            rig.cycle[leg] += p >= 1.0
            rig.phase[leg] = p % 1.0
        n = len(rig.outputs)
        if kind == "sample":
            rig.feed()
            last_sample = t
        else:
            rig.outputs += [(t, k, f) for k, f in core.tick(t)]
        sent = [1 for _t, k, _f in rig.outputs[n:] if k == keys.joint_setpoint("left", "knee_flexion")]
        ages_ms += [(t - last_sample) / MS] * len(sent)
    settled = ages_ms[40:]  # the slot grid has locked on within 0.2 s
    assert max(settled) == 0.0, f"{sum(a > 0 for a in settled)} of {len(settled)} setpoints re-sent an old phase"
    sent = np.array([t for t, k, _f in rig.outputs[first:] if k == keys.joint_setpoint("left", "knee_flexion")])
    assert np.diff(sent[40:]).min() >= 2 * MS, "two sends back to back"  # once locked on
    assert len(sent) / ((samples[-1] - t0) / 1e9) == pytest.approx(EXPECTED_RATE_HZ[spacing], abs=1.0)


def test_a_re_referenced_phase_drives_the_joints_as_the_models_own(model_dir):
    """Issue 37 item 3: a phase model whose 0 % is a site's event publishes every phase `phase_offset`
    later and says so; the trajectory subtracts it: the same setpoints, to rounding."""
    runs = []
    for offset in (0.0, 0.37, -0.21):
        core = TrajectoryCore(load_config(environ={}), model_dir)
        rig = Rig(core)
        rig.phase_offset = offset
        rig.start()
        rig.feed()
        runs.append([setpoints(rig.step()) for _ in range(600)])  # 3 s: two cycles and a half
    sent = [[(k, f["mode"], f["position_rad"]) for step in run for k, f in sorted(step.items())] for run in runs]
    assert len(sent[0]) > 1000 and {m for _k, m, _p in sent[0]} == {"track"}
    for other in sent[1:]:
        assert [(k, m) for k, m, _p in other] == [(k, m) for k, m, _p in sent[0]]
        assert np.allclose([p for *_km, p in other], [p for *_km, p in sent[0]], atol=1e-9)


def test_speed_change_blends_without_a_jump(model_dir):
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = Rig(core)
    rig.start(speed=0.5)
    rig.feed()
    for _ in range(150):
        prev = setpoints(rig.step())
    n_before = sum(k.startswith("exo/trajectory") for _, k, _ in rig.outputs)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=1.3))
    for _ in range(60):
        out = setpoints(rig.step())
        for key, f in out.items():
            assert abs(f["position_rad"] - prev[key]["position_rad"]) < math.radians(2.0)
        prev = out
    new = [f for _, k, f in rig.outputs if k.startswith("exo/trajectory")][n_before:]
    assert len(new) >= 6 and all(f["speed_m_s"] == pytest.approx(1.3) for f in new[:6])


def test_stale_inputs_never_drive_the_joints(model_dir):
    core, rig, _ = walking(model_dir, 10)
    for _ in range(15):  # phases stop arriving: 75 ms > 50 ms
        out = setpoints(rig.step(phases=False))
    assert all(f["mode"] == "hold" for f in out.values()) and core.counters["hold:stale_phase"] > 0
    for _ in range(15):  # states stop too: nothing is streamed at all
        out = rig.step(phases=False, states=False)
    assert out == [] and core.counters["stale_state"] > 0
    for _ in range(3):  # inputs return: walking resumes from the pose
        out = setpoints(rig.step())
    assert len(out) == 6 and all(f["mode"] == "track" for f in out.values())


class HeldJointRig(Rig):
    """One joint held away from where it is commanded (a bridge fault, a blocked actuator)."""

    held: tuple[str, str] | None = None
    held_rad = 0.0

    def measured(self, leg: str, joint: str) -> float:
        return self.held_rad if (leg, joint) == self.held else super().measured(leg, joint)


def last_sent(rig: Rig, key: str) -> dict:
    return next(f for _t, k, f in reversed(rig.outputs) if k == key)


def held_away(model_dir, joint: tuple[str, str], degrees: float,
              mode: str = "walk") -> tuple[TrajectoryCore, HeldJointRig, str, dict]:
    """A core that walked (or stood) 120 control steps, then `joint` held `degrees` away from its last
    setpoint: (core, rig, the joint's setpoint key, that setpoint)."""
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = HeldJointRig(core)
    rig.start(mode=mode)
    rig.feed()
    key = keys.joint_setpoint(*joint)
    for _ in range(120):
        rig.step()
    last = last_sent(rig, key)
    rig.held, rig.held_rad = joint, last["position_rad"] + math.radians(degrees)
    return core, rig, key, last


@pytest.mark.parametrize(("silent_ms", "resumes_from"), [(90, "last setpoint"), (150, "the joint")])
def test_a_stream_paused_on_stale_states_resumes_from_what_the_joint_is_commanded(model_dir, silent_ms,
                                                                                 resumes_from):
    """Within the bridge's setpoint timeout of the last setpoint the bridge still holds the joint to
    it: the stream resumes there (CI once saw a 21° step to where a held joint was). After that the
    bridge holds the joint where it is, and so does the stream."""
    joint = ("right", "hip_flexion")
    core, rig, key, _ = held_away(model_dir, joint, 20.0)
    rig.step()  # one state of the held joint, then it goes silent
    for _ in range(silent_ms // 5):
        rig.step(silent=(joint,))
    assert core.counters["stale_state"] > 0
    t_last, last = [(t, f) for t, k, f in rig.outputs if k == key][-1]
    assert rig.t - t_last >= 10 * MS  # nothing went out once its state was stale
    out = setpoints(rig.step())[key]
    gap_ms = (rig.t - t_last) / MS
    if resumes_from == "last setpoint":
        assert gap_ms <= core.cfg.bridge.setpoint_timeout_ms
        assert abs(out["position_rad"] - last["position_rad"]) < math.radians(1.0), (out, last)
    else:
        assert gap_ms > core.cfg.bridge.setpoint_timeout_ms
        assert abs(out["position_rad"] - rig.held_rad) < math.radians(1.0), (out, rig.held_rad)
    for _ in range(200):  # then walking goes on, blended onto a cycle anchored where the joint is
        out = setpoints(rig.step())[key]
        assert out["mode"] == "track" and within_limits(core, [(key, out)])


def test_after_a_stall_past_the_bridge_timeout_a_hold_re_latches_where_the_joint_was_held(model_dir):
    """This process stalled (no tick, no input handled) for longer than the bridge's setpoint timeout:
    the bridge has held the joint where it was, so the hold re-latches there, not at its old latch; a
    shorter stall keeps the latch."""
    core, rig, key, last = held_away(model_dir, ("left", "knee_flexion"), 20.0, "stand")
    rig.step(dt_ms=20.0)  # within the timeout: the bridge holds the latch
    assert last_sent(rig, key)["position_rad"] == last["position_rad"]
    out = setpoints(rig.step(dt_ms=150.0))[key]
    assert out["mode"] == "hold" and out["position_rad"] == pytest.approx(rig.held_rad, abs=1e-9)
    for _ in range(50):
        rig.step()
    assert last_sent(rig, key)["position_rad"] == out["position_rad"]
    assert core.counters["resumed_after_timeout"] == len(ALL_JOINTS)


def test_a_walk_goes_on_along_its_cycle_through_stalls_of_the_process():
    """Stalls past the bridge's timeout while walking (the shipped model, joints that follow their
    setpoints): the stream goes on along its cycle, and no cycle falls back. Restarted from where the
    bridge held each joint, the blend dragged a swing towards that pose and the next cycle, anchored
    off the gait, fell back (a live run's knee; 12 of 30 such stalls)."""
    core = TrajectoryCore(load_config(environ={}), None)
    rig = FollowingRig(core)
    rig.start(speed=1.2)
    rig.feed()
    for _ in range(200):
        rig.step()
    for _ in range(30):  # a stall every 0.32 s: eight cycles, stalls at every part of them
        out = setpoints(rig.step(dt_ms=80.0))
        assert len(out) == 6 and all(f["mode"] == "track" for f in out.values())
        for _ in range(48):
            rig.step()
    assert core.counters["resumed_after_timeout"] >= 30
    assert core.counters["fallbacks"] == 0, dict(core.model.safety.counters)


def test_stand_right_after_an_estop_starts_where_the_joint_is(model_dir):
    """An e-stop drops what the joints were commanded at once, not at the next tick: a stand that
    follows within one tick starts its way to standing where each joint is measured (the bridge held
    them there), at rest."""
    _, rig, key, _ = held_away(model_dir, ("right", "knee_flexion"), 10.0)
    rig.feed()
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="estop", speed_m_s=0.8))
    t_release = rig.t
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=0.8))
    for _ in range(4):
        rig.step()
    first = next(f for t, k, f in rig.outputs if k == key and t > t_release)
    assert first["position_rad"] == pytest.approx(rig.held_rad, abs=1e-4) and abs(first["velocity_rad_s"]) < 1e-2
    assert last_sent(rig, key)["position_rad"] == pytest.approx(rig.held_rad, abs=math.radians(0.05))


def test_a_walk_during_an_estop_is_refused_and_the_release_holds_where_the_drives_were(model_dir):
    """Issue 33: `estop`, then `walk` (the trajectory service tracked it while the bridge held the
    drives), then the release: the release's holds latched its own last track setpoint, 15° from
    where the drives were held. The latch is the bridge's rule (shared/estop.py): the walk is refused,
    nothing streams, and the release holds each joint where it is measured."""
    _, rig, key, _ = held_away(model_dir, ("right", "hip_flexion"), 15.0)
    core = rig.core
    rig.feed()
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="estop"))
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    assert core.counters["estop_refused"] == 1 and core.mode == "estop"
    for _ in range(200):  # a second of e-stop: nothing goes out, no cycle is planned
        assert [k for k, _f in rig.step() if k.endswith("/setpoint") or k.startswith("exo/trajectory")] == []
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand"))
    for _ in range(40):  # the first 200 ms after the release: on the way to standing, gently
        out = setpoints(rig.step())
        if key in out:
            assert abs(out[key]["position_rad"] - rig.held_rad) <= math.radians(0.5), out[key]
    first = next(f for t, k, f in rig.outputs if k == key and t > rig.t - 40 * 5 * MS)
    assert first["position_rad"] == pytest.approx(rig.held_rad, abs=1e-4) and abs(first["velocity_rad_s"]) < 1e-2
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    assert core.mode == "walk", "released: commands are taken again"


def test_no_period_means_hold(model_dir):
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = Rig(core)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    rig.feed()
    out = setpoints(rig.step())
    assert len(out) == 6 and all(f["mode"] == "hold" for f in out.values())
    assert core.counters["hold:no_period"] > 0


def test_service_process_streams_setpoints_at_control_rate_and_stops_on_estop(router, cfg, overrides, model_dir):
    from shared.node import Node

    # inputs at 25 Hz, setpoints must come at the 200 Hz tick (stale threshold widened to the input rate)
    extra = {"models.dir": str(model_dir), "trajectory.stale_after_ms": 200.0}
    args = [*set_args({**overrides, **extra}), "service", "trajectory", "--duration", "40"]
    child = subprocess.Popen(exo_cmd(*args), stderr=subprocess.PIPE, text=True)
    try:
        with Node("tester", cfg) as node:
            got: list[tuple[float, JointSetpoint]] = []
            node.subscribe(keys.ALL_JOINT_SETPOINTS, lambda m, k: got.append((time.monotonic(), m)))
            alive: set[str] = set()
            node.session.liveliness().declare_subscriber(keys.ALL_ALIVE, lambda s: alive.add(str(s.key_expr)),
                                                         history=True)
            deadline = time.monotonic() + 60
            while keys.alive("trajectory") not in alive and time.monotonic() < deadline:
                assert child.poll() is None, child.stderr.read()
                time.sleep(0.05)
            pubs = {k: node.publisher(k) for k in (keys.PILOT_PROFILE, keys.PILOT_COMMAND, keys.GAIT_PERIOD)}
            states = {lj: node.publisher(keys.joint_state(*lj)) for lj in ALL_JOINTS}
            phases = {leg: node.publisher(keys.gait_phase(leg)) for leg in LEGS}
            time.sleep(0.3)
            pubs[keys.PILOT_PROFILE].put(age_years=30, sex="F", height_m=1.7, mass_kg=62)
            pubs[keys.GAIT_PERIOD].put(period_s=PERIOD, std_s=0.05, prior_s=PERIOD, prior_std_s=0.05, speed_m_s=0.8)
            pubs[keys.PILOT_COMMAND].put(mode="walk", speed_m_s=0.8)
            t0 = time.monotonic()

            def feed_for(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    phase = ((time.monotonic() - t0) / PERIOD) % 1.0
                    for (leg, joint), pub in states.items():
                        x, y = zip(*SHAPES[joint], strict=True)
                        pub.put(leg=leg, joint=joint, position_rad=math.radians(float(np.interp(phase, x, y))),
                                velocity_rad_s=0.0)
                    for leg, pub in phases.items():
                        pub.put(leg=leg, phase=phase, uncertainty=0.01, valid=True)
                    time.sleep(0.04)

            feed_for(1.0)
            mark = time.monotonic()
            n0 = len(got)
            feed_for(2.0)
            window = [m for t, m in got[n0:] if mark + 0.2 <= t <= mark + 1.8]
            per_joint = len([m for m in window if m.leg == "left" and m.joint == "knee_flexion"]) / 1.6
            # ~200/s on an idle machine; the bound only proves tick-driven streaming (> 2x the input rate)
            # on a loaded shared CPU: rates belong in bench/, not in tests
            assert 60 <= per_joint <= 230, f"{per_joint:.0f} setpoints/s per joint, expected ~200"
            assert {(m.leg, m.joint) for m in window} == set(ALL_JOINTS)
            assert any(m.mode == "track" for m in window)
            cfg_limits = load_config(environ={})
            for m in window:
                lim = cfg_limits.limits(m.joint)
                assert lim.position_min <= m.position_rad <= lim.position_max
                assert abs(m.velocity_rad_s) <= lim.velocity_max
            pubs[keys.PILOT_COMMAND].put(mode="estop", speed_m_s=0.0)
            feed_for(0.5)
            n_stop = len(got)
            feed_for(0.8)
            assert len(got) == n_stop, "setpoints kept streaming after estop"
            assert child.poll() is None
    finally:
        child.terminate()
        assert child.wait(20) == 0


def test_service_refuses_to_start_without_its_model(overrides, tmp_path):
    result = run_exo(*set_args({**overrides, "models.dir": str(tmp_path)}), "service", "trajectory", "--duration", "5")
    assert result.returncode == 2
    assert "cannot start" in result.stderr and "trajectory.pt" in result.stderr


# --- gait initiation: the phase clock (closed loop: a pilot standing still gives no valid phase) ---
def test_walk_from_standing_starts_on_the_phase_clock_without_a_valid_estimate(model_dir):
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rig = Rig(core)
    hold, first = rig.stand_then_walk()  # standing: the estimator says invalid on every sample
    assert all(f["mode"] == "hold" for f in hold.values())
    t_start = rig.t  # the first phase sample after the command starts the clocks
    assert len(first) == 6 and all(f["mode"] == "track" for f in first.values()), "walking must start at once"
    for key, f in first.items():
        assert abs(f["position_rad"] - hold[key]["position_rad"]) < math.radians(1.0), "walking must start smoothly"
    assert core.legs["left"].clock == 0.0 and core.legs["right"].clock == 0.5
    prev, wraps = first, 0
    for _ in range(int(2.5 * PERIOD / 0.005)):  # 2.5 cycles, the estimate never valid (< unlocked_max_periods)
        before = core.legs["left"].clock
        out = setpoints(rig.step())
        wraps += core.legs["left"].clock < before
        assert len(out) == 6 and all(f["mode"] == "track" for f in out.values())
        assert within_limits(core, list(out.items()))
        for key, f in out.items():
            assert abs(f["position_rad"] - prev[key]["position_rad"]) < core.limits[f["joint"]].velocity_max * 0.0075
        prev = out
    assert wraps == 2 and core.legs["left"].clock == pytest.approx(((rig.t - t_start) / 1e9 / PERIOD) % 1.0, abs=1e-6)
    cycles = [k for _t, k, _f in rig.outputs if k == keys.trajectory("left", "knee_flexion")]
    assert len(cycles) == 3, "one cycle at the start, one per clock wrap"


def test_clock_hands_over_to_the_estimate_at_a_bounded_rate_never_backwards(model_dir):
    cfg = load_config(environ={})
    tc = cfg.trajectory
    core = TrajectoryCore(cfg, model_dir)
    rig = Rig(core)
    rig.stand_then_walk()
    # the estimator locks 0.3 cycles ahead of the clock (the rig's phase: 0.1 / 0.6 at the start)
    for leg in LEGS:
        rig.phase[leg] = (core.legs[leg].clock + 0.3) % 1.0
    rig.valid = True
    errors = []
    for _ in range(int(4.0 / 0.005)):
        before = core.legs["left"].clock
        out = setpoints(rig.step())
        assert len(out) == 6 and all(f["mode"] == "track" for f in out.values())
        advance = (core.legs["left"].clock - before) % 1.0
        assert 0.0 <= advance <= 0.005 / PERIOD + tc.phase_correction_per_s * 0.005 + 1e-9, "bounded, forwards"
        errors.append(((rig.phase["left"] - core.legs["left"].clock + 0.5) % 1.0) - 0.5)
    assert errors[0] == pytest.approx(0.3, abs=0.01)
    # corrected at the bounded rate down to the deadband, then left alone (runs free at 1 / period)
    assert errors[int(1.0 / 0.005)] == pytest.approx(0.3 - tc.phase_correction_per_s, abs=0.01)
    assert errors[-1] == pytest.approx(tc.phase_deadband, abs=1e-6)
    # inside the deadband the clock ignores the estimate: a closed loop's lag does not slow it down
    for leg in LEGS:
        rig.phase[leg] = (core.legs[leg].clock - 0.03) % 1.0
    clock0 = core.legs["left"].clock
    for _ in range(100):
        rig.step()
    assert core.legs["left"].clock == pytest.approx((clock0 + 0.5 / PERIOD) % 1.0, abs=1e-6)


def unlocked_hold(model_dir) -> tuple[TrajectoryCore, Rig]:
    """A walk whose estimate never became valid while the joints moved: both legs hold (`unlocked`)."""
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rig = Rig(core)
    rig.valid = False
    rig.start(mode="stand")
    rig.feed()
    rig.step()
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    rig.step()
    rig.velocity = 1.0
    for _ in range(int(cfg.trajectory.unlocked_max_periods * PERIOD / 0.005) + 2):
        out = setpoints(rig.step())
    assert all(f["mode"] == "hold" for f in out.values()) and all(lp.unlocked for lp in core.legs.values())
    return core, rig


def test_no_valid_estimate_for_too_long_holds_until_one_comes(model_dir):
    core, rig = unlocked_hold(model_dir)  # the joints move (the pilot's own motion) without a valid estimate
    assert core.counters["hold:unlocked"] > 0
    out = setpoints(rig.step())
    held = {k: f["position_rad"] for k, f in out.items()}
    for _ in range(40):  # still invalid: it stays on the hold, no step
        out = setpoints(rig.step())
        assert all(f["mode"] == "hold" and f["position_rad"] == held.setdefault(k, f["position_rad"])
                   for k, f in out.items())
    rig.valid = True
    for _ in range(3):
        out = setpoints(rig.step())
    assert all(f["mode"] == "track" for f in out.values()), "a valid estimate resumes walking"


def test_an_unlocked_hold_whose_joints_came_to_rest_walks_again_by_itself(model_dir):
    """Issue 33: the hold stops the joints, and a standing leg gives the estimator nothing: the
    old core held such a leg for good (a minute of holds on a crowded machine while `walk` was
    reported). At rest, it starts again as from a walk command, within one cycle."""
    core, rig = unlocked_hold(model_dir)
    rig.velocity = 0.0  # the drives followed the hold
    resumed_at = None
    for i in range(int(PERIOD / 0.005)):
        out = setpoints(rig.step())
        if len(out) == 6 and all(f["mode"] == "track" for f in out.values()):
            resumed_at = i
            break
    assert resumed_at is not None and resumed_at < 5, dict(core.counters)
    assert core.counters["resumed_from_rest"] == 2


def test_a_new_speed_lifts_an_unlocked_hold(model_dir):
    """A walk command that only changes the speed is a walk command too (it did not lift the hold)."""
    core, rig = unlocked_hold(model_dir)  # the joints still moving
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=1.0))
    assert not any(lp.unlocked for lp in core.legs.values())


def test_hold_and_estop_from_walking_freeze_where_the_setpoints_were(model_dir):
    core, rig, last = walking(model_dir, 200)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="hold", speed_m_s=0.8))
    held = setpoints(rig.step())
    for key, f in held.items():  # the pose commanded last, not the measured one (which lags it): no step
        assert f["mode"] == "hold"
        assert f["position_rad"] == pytest.approx(target(core.limits[f["joint"]], last[key]["position_rad"]))
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="estop"))
    assert rig.step() == []
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand"))
    out = setpoints(rig.step())  # released: on the way to standing, from where each joint is measured now
    for (leg, joint) in ALL_JOINTS:
        f = out[keys.joint_setpoint(leg, joint)]
        measured = target(core.limits[joint], rig.angle(joint, rig.phase[leg] - 0.005 / PERIOD))
        assert f["position_rad"] == pytest.approx(measured, abs=1e-4) and abs(f["velocity_rad_s"]) < 1e-2


@pytest.mark.parametrize("speed", [0.4, 0.8, 1.2])
def test_stand_from_walking_ends_standing_within_one_and_a_half_cycles(model_dir, speed):
    """Issue 33: `stand` while walking froze the joints mid-gait (knee 11°, hip -9°, a leg possibly in
    swing). Now both legs go to the upright standing pose (shared.pose) along one smooth path from
    what they were commanded: no step, every setpoint within the position, velocity and acceleration
    limits, standing (mode hold at the pose) within 1.5 cycles."""
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rig = FollowingRig(core)
    rig.start(speed=speed)
    rig.feed()
    for _ in range(300):  # 1.5 s of walking
        rig.step()
    assert core.counters["generated"] > 0
    before = setpoints([(k, f) for _t, k, f in rig.outputs[-12:]])
    assert all(f["mode"] == "track" for f in before.values())
    t_stand = rig.t
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=speed))
    last = {k: (f["position_rad"], f["velocity_rad_s"]) for k, f in before.items()}
    standing_at = None
    for _ in range(int(1.5 * PERIOD / 0.005) + 2):
        out = setpoints(rig.step())
        for k, f in out.items():
            lim = core.limits[f["joint"]]
            assert lim.position_min <= f["position_rad"] <= lim.position_max and abs(f["velocity_rad_s"]) <= \
                lim.velocity_max, (k, f)
            p0, v0 = last[k]
            assert abs(f["position_rad"] - p0) <= lim.velocity_max * 0.005 + 1e-9, (k, f, p0)  # no step
            assert abs(f["velocity_rad_s"] - v0) <= lim.acceleration_max * 0.005 * 1.05 + 1e-6, (k, f, v0)
            last[k] = (f["position_rad"], f["velocity_rad_s"])
        if out and all(f["mode"] == "hold" for f in out.values()) and standing_at is None:
            standing_at = rig.t
    assert standing_at is not None and standing_at - t_stand <= 1.5 * PERIOD * 1e9, dict(core.counters)
    for f in setpoints(rig.step()).values():
        assert f["mode"] == "hold" and f["velocity_rad_s"] == 0.0
        assert f["position_rad"] == pytest.approx(target(core.limits[f["joint"]], standing_rad(f["joint"])))
    assert core.counters["clamped"] == 0


def test_a_moving_leg_without_a_valid_estimate_holds_instead_of_guessing_its_phase(model_dir):
    """A walk command while the legs move (a pilot already walking, a phase service restarting under
    a walking pilot) does not start the clock at 0 / 0.5 against them: it waits for the estimate."""
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = Rig(core)
    rig.valid, rig.velocity = False, 1.0
    rig.start()
    rig.feed()
    for _ in range(20):
        out = setpoints(rig.step())
        assert all(f["mode"] == "hold" for f in out.values())
    assert core.counters["hold:moving_without_phase"] > 0 and core.legs["left"].clock is None
    rig.valid = True
    for _ in range(3):
        out = setpoints(rig.step())
    assert all(f["mode"] == "track" for f in out.values())
    assert core.legs["left"].clock == pytest.approx(rig.phase["left"], abs=1e-9), "the clock starts on the estimate"


def _cycle_at(fields: dict, phase: float) -> float:
    return float(np.interp(phase, fields["phase"], fields["position_rad"]))


def test_cycles_after_a_start_from_rest_or_a_speed_change_anchor_to_the_gait_not_the_pose(model_dir):
    """A held pose, or the old speed's gait, is not a point of the new gait: until the clock wraps, the
    cycles pass through the population's gait at the clock's phase (the blend connects them); from
    the wrap on they are anchored where the joints are."""
    cfg = load_config(environ={})
    core = TrajectoryCore(cfg, model_dir)
    rig = Rig(core)
    rig.stand_then_walk()
    first = {f["joint"]: f for _t, k, f in rig.outputs if k.startswith("exo/trajectory/left/")}
    assert len(first) == 3 and core.legs["left"].gait_anchor
    for joint, f in first.items():
        assert _cycle_at(f, 0.0) == pytest.approx(core._gait_angle(joint, 0.8, 0.0), abs=math.radians(1.0)), joint

    n = len(rig.outputs)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=1.2))
    rig.step()
    clock = core.legs["left"].clock
    changed = {f["joint"]: f for _t, k, f in rig.outputs[n:] if k.startswith("exo/trajectory/left/")}
    assert len(changed) == 3 and not any(f["fallback"] for f in changed.values())
    for joint, f in changed.items():
        assert _cycle_at(f, clock) == pytest.approx(core._gait_angle(joint, 1.2, clock), abs=math.radians(1.0)), joint

    for _ in range(int(1.1 * PERIOD / 0.005)):  # past the wrap
        rig.step()
    assert not core.legs["left"].gait_anchor, "after the wrap, cycles anchor where the joints are"


def test_a_joint_without_fresh_states_does_not_make_its_leg_regenerate_on_every_sample(model_dir):
    """A drill found it: left hip flexion's states stale (CAN delay) made every phase sample
    regenerate the whole leg; the knee got a new blend each 5 ms, the chain was cut, the knee's
    setpoint jumped 52 deg in 5 ms. Now only the joint that needs a cycle is regenerated."""
    core, rig, _ = walking(model_dir, int(1.2 * PERIOD / 0.005))
    n = len(rig.outputs)
    silent = {("left", "hip_flexion")}
    prev = None
    for _ in range(int(0.6 / 0.005)):
        out = setpoints(rig.step(silent=silent))
        knee = out.get(keys.joint_setpoint("left", "knee_flexion"))
        if knee and prev:
            assert abs(knee["position_rad"] - prev["position_rad"]) < core.limits["knee_flexion"].velocity_max * 0.0075
        prev = knee or prev
    knee_cycles = [k for _t, k, _f in rig.outputs[n:] if k == keys.trajectory("left", "knee_flexion")]
    assert len(knee_cycles) <= 2, f"{len(knee_cycles)} knee cycles in 0.6 s: regenerated on every sample"
    assert keys.joint_setpoint("left", "hip_flexion") not in setpoints(rig.step(silent=silent))


def test_late_phase_samples_neither_stop_the_clock_nor_make_the_joints_jump(model_dir):
    """CI found it: the phase service stalled while the trajectory went on from its clock; then the
    backlog came, each sample stale on arrival. One stopped the clock, the next fresh one restarted it
    at the estimate (which in a closed loop lags the clock) while the cycle kept its reference: every
    joint jumped (hip 42 deg in 5 ms). A late sample is now counted and ignored; a clock that stops
    for any reason holds the leg where it was commanded, and walking resumes blended from there."""
    core, rig, last = walking(model_dir, int(1.5 * PERIOD / 0.005))
    cfg = core.cfg
    prev = {k: f["position_rad"] for k, f in last.items()}

    def check(out) -> None:
        for k, f in setpoints(out).items():
            step = abs(f["position_rad"] - prev[k])
            assert step <= core.limits[f["joint"]].velocity_max * 0.005 + 1e-6, (k, math.degrees(step))
            prev[k] = f["position_rad"]

    stall_ms = cfg.trajectory.stale_after_ms + 15
    for _ in range(int(cfg.trajectory.stale_after_ms / 5) - 2):  # the phase service stalls; the clock goes on
        check(rig.step(phases=False))
    for leg in LEGS:  # its estimate lags the clock, as the joints lag the setpoints (beyond the deadband)
        rig.phase[leg] = (core.legs[leg].clock - 0.15) % 1.0
    for leg in LEGS:  # the backlog: a sample measured long ago, out of order behind a newer one
        late = GaitPhase(**header(rig.t - int(stall_ms * MS)), leg=leg, phase=rig.phase[leg],
                         uncertainty=0.01, valid=True, cycle=rig.cycle[leg])
        rig.send(keys.gait_phase(leg), late)
    assert core.counters["phase_late"] == 2
    for _ in range(int(2.0 / 0.005)):  # then fresh samples, lagging
        check(rig.step())


def _cycle_generated_late(model_dir, delay_ms: float) -> tuple[TrajectoryCore, dict]:
    """A walking core past its first wrap (cycles anchor where the joints are) regenerates the left
    knee from one sample of every joint and phase, handled `delay_ms` after it was measured."""
    core, rig, _ = walking(model_dir, int(1.3 * PERIOD / 0.005))
    while not 0.55 < rig.phase["left"] < 0.65:  # the knee's swing, where it moves fastest
        rig.step()
    core.legs["left"].dirty.add("knee_flexion")
    measured = rig.t + 5 * MS
    rig.phase["left"] += 0.005 / PERIOD
    rig.t = measured + int(delay_ms * MS)  # everything measured at `measured` arrives now
    for joint in JOINTS:
        rig.send(keys.joint_state("left", joint), JointState(
            **header(measured), leg="left", joint=joint, position_rad=rig.angle(joint, rig.phase["left"]),
            velocity_rad_s=0.0))
    rig.send(keys.gait_phase("left"), GaitPhase(**header(measured), leg="left", phase=rig.phase["left"],
                                                uncertainty=0.01, valid=True, cycle=rig.cycle["left"]))
    cycles = [f for _t, k, f in rig.outputs if k == keys.trajectory("left", "knee_flexion")]
    return core, cycles[-1]


def test_a_cycle_anchors_the_measured_angle_at_the_phase_it_was_measured_not_when_it_arrived(model_dir):
    """A CI run found it (the offline re-run disagreed with the live one by 0.07 rad): under load the
    trajectory service read a joint sample late and bent the new cycle through the angle the knee had
    then, at the phase the clock had now. Anchored at the sample's own phase, the cycle does not
    depend on how late the sample was read."""
    _core, on_time = _cycle_generated_late(model_dir, 0.0)
    core, late = _cycle_generated_late(model_dir, 30.0)
    assert core.cfg.trajectory.stale_after_ms > 30  # still fresh: it is used
    difference = np.abs(np.array(late["position_rad"]) - np.array(on_time["position_rad"]))
    assert difference.max() < math.radians(0.3), math.degrees(difference.max())


def _left_cycles(rig: Rig, joint: str) -> list[dict]:
    return [f for _t, k, f in rig.outputs if k == keys.trajectory("left", joint)]


def _walk_cycles(model_dir, offset_deg: dict[str, float], cycles: float) -> tuple[TrajectoryCore, Rig]:
    core = TrajectoryCore(load_config(environ={}), model_dir)
    # The synthetic persons differ by offsets alone, so their residual covariance makes one anchor
    # shift the whole cycle already; real residuals are also local (the shipped hip abduction's). A
    # covariance without a common offset: what the anchor alone does is local, what moves all is the
    # offset of the last cycle.
    core.model.joints["knee_flexion"].anchor_cov = np.eye(11) * math.radians(3.0) ** 2
    rig = Rig(core)
    rig.offset_deg = offset_deg
    rig.stand_then_walk()
    rig.valid = True  # walking: the estimator locks
    for _ in range(int(cycles * PERIOD / 0.005)):
        rig.step()
    return core, rig


def test_the_last_cycles_offset_moves_the_whole_next_cycle(model_dir):
    """Encoders 10° off the models' convention on the knee: one anchor bends the cycle near the current
    phase only; from the first full cycle walked on, its measured offset moves the whole next cycle
    (the cycle's mean follows the encoders), and every cycle says which offset it was conditioned on."""
    shift = 10.0
    core, rig = _walk_cycles(model_dir, {"knee_flexion": shift}, 8.2)
    _, plain = _walk_cycles(model_dir, {}, 8.2)
    shifted, unshifted = _left_cycles(rig, "knee_flexion"), _left_cycles(plain, "knee_flexion")
    for f in shifted:
        encode(Trajectory(**header(0), **f))  # a valid message that goes on the bus, offset included
    assert [f["last_cycle_offset_rad"] for f in shifted[:2]] == [None, None], "the first cycles know no offset"
    learnt = [f for f in shifted if f["last_cycle_offset_rad"] is not None]
    assert len(learnt) >= 2, [f["last_cycle_offset_rad"] for f in shifted]
    gap = math.degrees(learnt[-1]["last_cycle_offset_rad"] - unshifted[-1]["last_cycle_offset_rad"])
    assert gap > 0.8 * shift

    def mean_gap(i: int) -> float:
        return math.degrees(np.mean(shifted[i]["position_rad"]) - np.mean(unshifted[i]["position_rad"]))

    assert mean_gap(1) < 0.3 * shift, "before a cycle is measured, the anchor bends the cycle only locally"
    assert mean_gap(-1) == pytest.approx(shift, abs=0.5), "the offset moved the whole cycle onto the encoders'"
    assert core.tracks[("left", "hip_flexion")].last_cycle_offset_rad == pytest.approx(
        plain.core.tracks[("left", "hip_flexion")].last_cycle_offset_rad, abs=1e-3), "the other joints are unmoved"
    assert within_limits(core, [(k, f) for _t, k, f in rig.outputs])


def test_a_new_pilot_or_an_interrupted_cycle_gives_no_offset(model_dir):
    """The offset belongs to a pilot: a new profile forgets it; a cycle that stopped halfway (a hold)
    gives none."""
    core, rig = _walk_cycles(model_dir, {"knee_flexion": 6.0}, 3.2)
    track = core.tracks[("left", "knee_flexion")]
    assert track.last_cycle_offset_rad is not None
    rig.send(keys.PILOT_PROFILE, PilotProfile(**header(rig.t), age_years=60, sex="M", height_m=1.8, mass_kg=80))
    assert all(t.last_cycle_offset_rad is None for t in core.tracks.values())

    core, rig = _walk_cycles(model_dir, {"knee_flexion": 6.0}, 1.5)  # the first cycle is a start's
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=0.8))
    for _ in range(int(0.6 * PERIOD / 0.005)):
        rig.step()
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="walk", speed_m_s=0.8))
    for _ in range(int(0.9 * PERIOD / 0.005)):
        rig.step()
    assert core.tracks[("left", "knee_flexion")].last_cycle_offset_rad is None


class FollowingRig(Rig):
    """A closed loop: each joint follows its setpoints through a first-order actuator lag as long as
    the setpoints' lookahead (`trajectory.lookahead_s`), so the joint is where the reference is now."""

    TAU_S = 0.01

    def __init__(self, core: TrajectoryCore) -> None:
        super().__init__(core)
        self.position: dict[tuple[str, str], float] = {}

    def measured(self, leg: str, joint: str) -> float:
        return self.position.setdefault((leg, joint), self.angle(joint, self.phase[leg]))

    def step(self, dt_ms: float = 5.0, **feed) -> list[tuple[str, dict]]:
        out = super().step(dt_ms, **feed)
        for f in setpoints(out).values():
            key = (f["leg"], f["joint"])
            here = self.measured(*key)
            self.position[key] = here + (f["position_rad"] - here) * (1 - math.exp(-dt_ms / 1000 / self.TAU_S))
        return out


def test_in_a_closed_loop_the_offset_does_not_drift(model_dir):
    """Joints that follow their setpoints (through a lag) measure what was commanded: that is no news
    about the pilot, and the offset must stay where its first cycle put it. Taken afresh each cycle
    from the measured mean, it integrated the anchor's pull on the command (14° in 40 cycles of
    `exo up --sim`)."""
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = FollowingRig(core)
    rig.stand_then_walk()
    rig.valid = True
    for _ in range(int(20.2 * PERIOD / 0.005)):
        rig.step()
    for joint in JOINTS:
        offsets = [f["last_cycle_offset_rad"] for f in _left_cycles(rig, joint)]
        known = np.degrees([o for o in offsets if o is not None])
        assert len(known) >= 15, joint
        assert np.ptp(known[2:]) < 1.0, (joint, known.round(2).tolist())


def test_a_wild_offset_is_bounded_and_goes_into_a_message(model_dir):
    """A joint stuck far from the gait is not a convention: its offset counts as OFFSET_MAX, and the
    bounded value still encodes (a numpy scalar did not: the offline re-run failed on it)."""
    from services.trajectory.generator import OFFSET_MAX, history_offset

    core = TrajectoryCore(load_config(environ={}), model_dir)
    jm = core.model.joints["knee_flexion"]
    for far in (2.0, -2.0):
        offset = history_offset(jm, far, 0.8)
        assert type(offset) is float and abs(offset) == pytest.approx(OFFSET_MAX)
    core, rig = _walk_cycles(model_dir, {"knee_flexion": 60.0}, 4.2)
    last = _left_cycles(rig, "knee_flexion")[-1]
    assert last["last_cycle_offset_rad"] == pytest.approx(OFFSET_MAX)
    encode(Trajectory(**header(0), **last))
    assert within_limits(core, [(k, f) for _t, k, f in rig.outputs])


def test_a_walk_begun_mid_cycle_gives_no_offset_until_a_whole_cycle(model_dir):
    """A pilot already walking (a valid estimate at the walk command, phase 0.1): the cycle it began in
    is a part of one, and its mean would carry the shape of the phases it missed."""
    core, rig, _ = walking(model_dir)
    track = core.tracks[("left", "knee_flexion")]
    wraps = []
    for _ in range(int(2.5 * PERIOD / 0.005)):
        before = core.legs["left"].clock
        rig.step()
        if before is not None and core.legs["left"].clock is not None and core.legs["left"].clock < before:
            wraps.append(track.last_cycle_offset_rad)
    assert len(wraps) == 2 and wraps[0] is None and wraps[1] is not None


def test_the_offset_refines_by_a_bounded_step_and_an_estop_forgets_it(model_dir):
    """Encoders 15° below the knee's convention: in stance the pilot is beyond the -5° limit the
    setpoints are held at, so measured minus commanded cannot meet there, and the rest of the cycle
    is pushed down to make up for it (unbounded: 4.1° past the first offset at the next cycle). The
    refinement stops REFINE_MAX from the first offset. An e-stop forgets what was learnt."""
    from services.trajectory.core import REFINE_MAX

    core, rig = _walk_cycles(model_dir, {"knee_flexion": -15.0}, 8.2)
    track = core.tracks[("left", "knee_flexion")]
    learnt = [f["last_cycle_offset_rad"] for f in _left_cycles(rig, "knee_flexion") if f["last_cycle_offset_rad"]]
    assert len(learnt) >= 4 and track.first_offset_rad == learnt[0]
    assert math.isclose(REFINE_MAX, math.radians(3.0))
    assert all(abs(o - track.first_offset_rad) <= math.radians(3.0) + 1e-12 for o in learnt)
    assert within_limits(core, [(k, f) for _t, k, f in rig.outputs])
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="estop", speed_m_s=0.0))
    assert all(t.last_cycle_offset_rad is None and t.first_offset_rad is None for t in core.tracks.values())


def test_a_non_finite_sample_voids_the_cycle():
    from services.trajectory.core import CycleTally

    tally = CycleTally()
    tally.next_cycle()
    for i in range(300):
        tally.add(i * 5 * MS, 0.3, 0.3)
    assert tally.means(1.2) == pytest.approx((0.3, 0.3))
    tally.add(301 * 5 * MS, float("nan"), 0.3)
    assert tally.means(1.2) is None


def test_a_leg_held_while_walking_raises_a_fault_and_clears_it_when_it_tracks(model_dir):
    """Issue 33: a hold against the pilot's `walk` longer than `trajectory.held_fault_s` is never
    silent: one `held_against_mode` fault per leg (what, since when, why), cleared on tracking."""
    _core, rig = unlocked_hold(model_dir)  # ~4.4 s of walking without a valid estimate, the joints moving
    for _ in range(int(1.2 / 0.005)):  # held longer than held_fault_s (1 s)
        rig.step()
    raised = [(t, f) for t, k, f in rig.outputs if k == keys.FAULT and f["active"]]
    assert sorted(f["leg"] for _t, f in raised) == ["left", "right"], raised
    for _t, f in raised:
        assert f["code"] == "held_against_mode" and f["service"] == "trajectory" and f["severity"] == "hold"
        assert "while walking: no valid phase estimate while the joints move" in f["message"], f["message"]
    rig.valid = True
    for _ in range(5):
        rig.step()
    cleared = [f for _t, k, f in rig.outputs if k == keys.FAULT and not f["active"]]
    assert sorted(f["leg"] for f in cleared) == ["left", "right"] and "tracking again" in cleared[0]["message"]
    Fault(**header(rig.t), **cleared[0])  # a valid message


def test_standing_or_a_short_hold_raises_no_held_fault(model_dir):
    core, rig, _ = walking(model_dir, 100)
    for _ in range(int(0.5 / 0.005)):  # half a second without phases: holds, shorter than held_fault_s
        rig.step(phases=False)
    for _ in range(100):
        rig.step()
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=0.8))
    for _ in range(400):
        rig.step()
    assert not [f for _t, k, f in rig.outputs if k == keys.FAULT], core.counters



def _walking_at(model_dir, speed: float) -> tuple[TrajectoryCore, FollowingRig]:
    core = TrajectoryCore(load_config(environ={}), model_dir)
    rig = FollowingRig(core)
    rig.start(speed=speed)
    rig.feed()
    for _ in range(300):
        rig.step()
    return core, rig


def _stand_without_a_step(core: TrajectoryCore, rig: FollowingRig, seconds: float, states=lambda _i: True) -> None:
    """`seconds` of 5 ms steps (states where `states(i)`): no setpoint steps beyond the velocity limit;
    then every joint holds the standing pose."""
    last: dict[str, float] = {}
    for i in range(int(seconds / 0.005)):
        for k, f in setpoints(rig.step(states=states(i))).items():
            if k in last:
                assert abs(f["position_rad"] - last[k]) <= core.limits[f["joint"]].velocity_max * 0.005 + 1e-9
            last[k] = f["position_rad"]
    out = setpoints(rig.step())
    assert len(out) == 6, out
    for f in out.values():
        assert f["mode"] == "hold"
        assert f["position_rad"] == pytest.approx(target(core.limits[f["joint"]], standing_rad(f["joint"])))


def test_a_stand_given_while_the_states_are_late_still_ends_standing(model_dir):
    """Seen in `exo up --sim` on the loaded machine: the states were stale at the `stand`, no joint
    started its way to standing, and the legs froze mid-gait (knee 25.7°). A joint whose state
    returns starts then, from where it is commanded, at rest."""
    core, rig = _walking_at(model_dir, 0.8)
    for _ in range(12):  # 60 ms without states: every joint stale
        rig.step(states=False)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=0.8))
    _stand_without_a_step(core, rig, 6.5)


def test_a_path_to_standing_through_repeated_stale_states_ends_standing(model_dir):
    """Seen in test_operator_day on a loaded machine: every stale state restarted the path at rest from
    the held position, and for 20 s the joints crept along the gentle start (0.3 deg). A path paused by
    stale states goes on from the point sent last: it arrives (a little later), never with a step."""
    core, rig = _walking_at(model_dir, 0.8)
    rig.send(keys.PILOT_COMMAND, WalkCommand(**header(rig.t), mode="stand", speed_m_s=0.8))
    # every 100 ms, 60 ms without states: more than half the time stale
    _stand_without_a_step(core, rig, 12.0, states=lambda i: i % 20 >= 12)
