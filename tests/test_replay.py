"""Replay: a recording of real publisher processes is replayed into a router while a second recorder
records; key set, message counts and payloads come out the same."""

from __future__ import annotations

import collections
import importlib
import importlib.util
import itertools
import json
import math
import signal
import time

import can
import msgspec
import pytest
from conftest import run_exo, set_args, wait_for
from helpers.recording import Alive, series, start_publisher, start_recorder

from bench.bench_recorder import sine_gait
from recorder.reader import read_all, wall_minus_monotonic_ns
from shared import keys


def _record(overrides, out, alive, *publishers: str, seconds: float = 1.5):
    rec = start_recorder(overrides, out)
    try:
        assert alive.wait("recorder")
        pubs = [start_publisher(overrides["zenoh.connect"][0], name, seconds) for name in publishers]
        assert [p.wait(30) for p in pubs] == [0] * len(pubs)
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err[-2000:]
    assert alive.wait_gone("recorder")


def _by_key(path):
    messages, _ = read_all(path)
    out = collections.defaultdict(list)
    for m in messages:
        out[m.key].append(m.data)
    return out


def test_replay_reproduces_key_set_and_counts(router, overrides, tmp_path):
    alive = Alive(router)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    _record(overrides, first, alive, "pubA", "pubB")

    rec = start_recorder(overrides, second)
    try:
        assert alive.wait("recorder")
        done = run_exo(*set_args(overrides), "replay", str(first), "--rate", "3", "--live")
        assert done.returncode == 0, done.stderr[-2000:]
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.communicate(timeout=30)
    assert series(second) == [second]

    original, replayed = _by_key(first), _by_key(second)
    # Live traffic of the second run besides the replay: the replayer's and this recorder's health.
    own = {keys.health("replay"), keys.health("recorder")}
    assert set(replayed) - set(original) <= own
    compared = set(original) - own
    assert keys.joint_state("right", "hip_abduction") in compared and keys.CAN_RX in compared
    assert {k: len(original[k]) for k in compared} == {k: len(replayed[k]) for k in compared}
    # Verbatim payloads, in their original order per key.
    for key in compared:
        assert replayed[key] == original[key], key
    assert f"replayed {sum(len(original[k]) for k in original)} messages" in done.stdout


def test_replay_filters_keys_and_restamps(router, overrides, tmp_path):
    alive = Alive(router)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    _record(overrides, first, alive, "pubC", seconds=0.5)
    rec = start_recorder(overrides, second)
    try:
        assert alive.wait("recorder")
        started = time.monotonic_ns()
        done = run_exo(*set_args(overrides), "replay", str(first), "--rate", "0", "--live",
                       "--keys", "exo/gait/*/phase", "--restamp")
        assert done.returncode == 0, done.stderr[-2000:]
        time.sleep(0.5)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.communicate(timeout=30)
    original, replayed = _by_key(first), _by_key(second)
    phases = {keys.gait_phase(leg) for leg in keys.LEGS}
    assert set(replayed) - {keys.health("replay"), keys.health("recorder")} == phases
    for key in phases:
        old, new = [json.loads(d) for d in original[key]], [json.loads(d) for d in replayed[key]]
        assert all(n["stamp_ns"] > started > o["stamp_ns"] for o, n in zip(old, new, strict=True))
        assert [{**o, "stamp_ns": 0} for o in old] == [{**n, "stamp_ns": 0} for n in new]


def _control_recording(cfg, path):
    """A small recording with states, setpoints and a pilot command (written directly)."""
    from recorder.writer import RecordingWriter
    from shared.messages import JointSetpoint, JointState, WalkCommand, encode, now_ns

    writer = RecordingWriter(path, cfg.record, {}, [])
    writer.open_next()
    t = time.time_ns()
    writer.write(t, keys.PILOT_COMMAND, encode(WalkCommand(mode="walk", speed_m_s=1.2, stamp_ns=now_ns(),
                                                           source="pilot", seq=0)))
    for i in range(20):
        for cls, key in ((JointState, keys.joint_state("left", "knee_flexion")),
                         (JointSetpoint, keys.joint_setpoint("left", "knee_flexion"))):
            writer.write(t + i * 1_000_000, key, encode(cls(leg="left", joint="knee_flexion", position_rad=0.3,
                                                            velocity_rad_s=0.0, stamp_ns=now_ns(), source="x", seq=i)))
    writer.close()


def test_replay_never_reaches_a_live_loop_unless_asked_and_never_its_controls_while_a_bridge_lives(
        router, cfg, overrides, tmp_path):
    from shared.node import Node

    source = tmp_path / "control.mcap"
    _control_recording(cfg, source)
    got: collections.Counter = collections.Counter()
    router.subscribe_raw("**", lambda s: got.update([str(s.key_expr)]))
    state, setpoint = keys.joint_state("left", "knee_flexion"), keys.joint_setpoint("left", "knee_flexion")

    done = run_exo(*set_args(overrides), "replay", str(source), "--rate", "0")  # default: its own prefix
    assert done.returncode == 0, done.stderr[-2000:]
    assert wait_for(lambda: got[f"replay/{setpoint}"] == 20)
    assert got[setpoint] == got[state] == got[keys.PILOT_COMMAND] == 0

    with Node("bridge", cfg):  # a live bridge's liveliness token
        done = run_exo(*set_args(overrides), "replay", str(source), "--rate", "0", "--live")
        assert done.returncode == 0 and "21 pilot commands and setpoints left out" in done.stderr
        assert wait_for(lambda: got[state] == 20)
        refused = run_exo(*set_args(overrides), "replay", str(source), "--rate", "0", "--live", "--allow-control")
        assert refused.returncode == 2 and "no simulated PCBs" in refused.stderr
        time.sleep(0.5)
        assert got[setpoint] == got[keys.PILOT_COMMAND] == 0, "nothing that moves a joint reached the live keys"
        with Node("sim", cfg):  # a simulated exoskeleton: asked explicitly, control keys may go
            done = run_exo(*set_args(overrides), "replay", str(source), "--rate", "0", "--live", "--allow-control")
            assert done.returncode == 0, done.stderr[-2000:]
            assert wait_for(lambda: got[setpoint] == 20 and got[keys.PILOT_COMMAND] == 1)


def test_replay_without_a_router_says_so_in_one_line_within_seconds(cfg, overrides, tmp_path):
    source = tmp_path / "control.mcap"
    _control_recording(cfg, source)
    started = time.monotonic()
    done = run_exo(*set_args(overrides), "replay", str(source))
    assert done.returncode == 1 and time.monotonic() - started < 8
    assert done.stderr.strip().count("\n") == 0 and "no Zenoh router" in done.stderr


# -- offline re-run -------------------------------------------------------------------------------
# Tiny cores with the ServiceCore interface: the offline loop is generic, so they exercise it fully
# (feedback between cores, ticks, freshness on the monotonic clock) while the real ones are written.
LATENCY_NS = 2_000_000  # recorded reception 2 ms after the stamp


class FakePhase:
    name = "phase"
    inputs = (keys.ALL_JOINT_STATES,)
    tick_hz = None

    def __init__(self, shift: float = 0.0) -> None:
        self.shift, self.stale = shift, 0

    def handle(self, key, msg, t_ns):
        if msg.joint != "hip_flexion":
            return []
        fresh = 0 <= t_ns - msg.stamp_ns < 50_000_000  # the same clock as stamp_ns, or this fails
        self.stale += not fresh
        phase = (msg.position_rad + self.shift) % 1.0
        return [(keys.gait_phase(msg.leg), {"leg": msg.leg, "phase": phase, "uncertainty": 0.01, "valid": fresh})]

    def tick(self, t_ns):
        return []

    def health(self):
        return {}


class FakePeriod:
    name = "period"
    inputs = (keys.ALL_GAIT_PHASES,)
    tick_hz = 2.0

    def __init__(self) -> None:
        self.phases = 0

    def handle(self, key, msg, t_ns):
        self.phases += 1
        return []

    def tick(self, t_ns):
        # Encodes how many phase outputs reached it: proves the phase → period feedback.
        period = 1.0 + self.phases / 1e4
        return [(keys.GAIT_PERIOD, {"period_s": period, "std_s": 0.0, "prior_s": 1.0, "prior_std_s": 0.0,
                                    "speed_m_s": 1.0})]

    def health(self):
        return {}


class FakeTrajectory:
    name = "trajectory"
    inputs = (keys.GAIT_PERIOD, keys.ALL_GAIT_PHASES)
    tick_hz = 50.0

    def __init__(self) -> None:
        self.phase, self.period = None, None

    def handle(self, key, msg, t_ns):
        if key == keys.GAIT_PERIOD:
            self.period = msg.period_s
        elif msg.leg == "left":
            self.phase = msg.phase
        return []

    def tick(self, t_ns):
        if self.phase is None or self.period is None:
            return []
        return [(keys.joint_setpoint("left", "knee_flexion"),
                 {"leg": "left", "joint": "knee_flexion", "position_rad": self.phase * self.period,
                  "velocity_rad_s": 0.0})]

    def health(self):
        return {}


def _synthetic_recording(path, cfg, seconds=3.0, hz=100.0, recorded_shift=0.1, trajectory_stall=None):
    """A recording as the recorder writes it: pilot profile and command, joint states of a walk
    (bridge, 1.1 s cycles within the joint limits), the old services' phases and setpoints; with
    `trajectory_stall` (from_s, to_s after the start), the trajectory service's health reports it."""
    from recorder.writer import RecordingWriter
    from shared.messages import GaitPhase, Health, JointSetpoint, JointState, PilotProfile, WalkCommand, encode

    mono0, offset = 10_000_000_000, 1_700_000_000_000_000_000
    writer = RecordingWriter(path, cfg.record, {}, [], clock=lambda: (mono0 + offset, mono0))
    writer.open_next()
    pilot = PilotProfile(stamp_ns=mono0, source="cli", seq=0, age_years=30, sex="F", height_m=1.7, mass_kg=65)
    walk = WalkCommand(stamp_ns=mono0, source="cli", seq=0, mode="walk", speed_m_s=1.0)
    writer.write(mono0 + offset, keys.PILOT_PROFILE, encode(pilot))
    writer.write(mono0 + offset, keys.PILOT_COMMAND, encode(walk))
    n = int(seconds * hz)
    for i in range(n):
        stamp = mono0 + 1_000_000 + int(i * 1e9 / hz)
        for leg in keys.LEGS:
            for joint in keys.JOINTS:
                pos, vel = sine_gait(leg, joint, i / hz)
                state = JointState(stamp_ns=stamp, source="bridge", seq=i, leg=leg, joint=joint, position_rad=pos,
                                   velocity_rad_s=vel)
                writer.write(stamp + LATENCY_NS + offset, keys.joint_state(leg, joint), encode(state))
                if joint == "hip_flexion":
                    hip = pos
            old = GaitPhase(stamp_ns=stamp + 3_000_000, source="phase", seq=i, leg=leg,
                            phase=(hip + recorded_shift) % 1.0, uncertainty=0.0, valid=True, input_stamp_ns=stamp)
            writer.write(stamp + 4_000_000 + offset, keys.gait_phase(leg), encode(old))
        if i % 2 == 0 and i > 0:
            sp = JointSetpoint(stamp_ns=stamp, source="trajectory", seq=i // 2, leg="left", joint="knee_flexion",
                               position_rad=0.0, velocity_rad_s=0.0)
            writer.write(stamp + 1_000_000 + offset, keys.joint_setpoint("left", "knee_flexion"), encode(sp))
    if trajectory_stall is not None:
        window = tuple(mono0 + int(t * 1e9) for t in trajectory_stall)
        health = Health(stamp_ns=window[1] + 1, source="trajectory", seq=0, service="trajectory", state="ok",
                        uptime_s=1.0, stalls_ns=[window])
        writer.write(window[1] + 1 + offset, keys.health("trajectory"), encode(health))
    writer.close()
    return n


def _outputs(path):
    messages, _ = read_all(path)
    return [(m.log_time_ns, m.key, m.data) for m in messages if m.key in _OUTPUT_KEYS]


_OUTPUT_KEYS = {keys.gait_phase("left"), keys.gait_phase("right"), keys.GAIT_PERIOD,
                keys.joint_setpoint("left", "knee_flexion")}


def test_offline_rerun_feeds_outputs_between_cores_deterministically(cfg, tmp_path):
    from exo.offline import rerun

    source = tmp_path / "run.mcap"
    n = _synthetic_recording(source, cfg)
    results = []
    for name in ("a.mcap", "b.mcap"):
        phase = FakePhase()
        result = rerun(cfg, [source], tmp_path, tmp_path / name, cores=[phase, FakePeriod(), FakeTrajectory()],
                       progress=False)
        assert phase.stale == 0, "recorded inputs must arrive on the clock of their stamps"
        results.append(result)
    assert _outputs(tmp_path / "a.mcap") == _outputs(tmp_path / "b.mcap"), "not deterministic"

    result = results[0]
    by_key = {k.key: k for k in result.keys}
    assert result.inputs == n * 6  # the joint states; the old services' outputs are replaced, not fed
    assert by_key[keys.gait_phase("left")].recorded == n and by_key[keys.gait_phase("left")].rerun == n
    assert abs(by_key[keys.gait_phase("left")].difference - 0.1) < 1e-6  # circular MAE of the 0.1 shift
    setpoints = by_key[keys.joint_setpoint("left", "knee_flexion")]
    assert setpoints.metric.startswith("RMS") and setpoints.difference > 0.1

    # Feedback: each period message counts the phase outputs produced before it; the last period
    # that trajectory saw went into its setpoints.
    messages, found = read_all(tmp_path / "a.mcap")
    periods = [json.loads(m.data) for m in messages if m.key == keys.GAIT_PERIOD]
    assert len(periods) == 6  # 2 Hz ticks over 3 s of inputs, from the first input on
    assert periods[0]["period_s"] == 1.0 and periods[-1]["period_s"] > 1.0 + 2 * 2.5 * 100 / 1e4 - 1e-9
    assert [p["seq"] for p in periods] == list(range(6)) and {p["source"] for p in periods} == {"period"}
    # The new file holds the outputs only, on the original clock offset (lines up with the original).
    assert {m.key for m in messages} == _OUTPUT_KEYS
    assert wall_minus_monotonic_ns(found) == 1_700_000_000_000_000_000
    assert "offline" in result.describe() and "circular MAE" in result.describe()


def test_offline_rerun_holds_a_core_still_where_its_live_service_stalled(cfg, tmp_path):
    """A CI run found it: on a loaded machine the live trajectory service stalled 100 ms; it never
    saw its inputs go stale, the re-run did, held the legs and disagreed for seconds. A stall the
    live service reported (`Health.stalls_ns`) now holds the re-run core still: no tick and no input
    in the window; what reached it meanwhile it handles at the window's end, then ticks again."""
    from exo.offline import rerun

    source = tmp_path / "run.mcap"
    _synthetic_recording(source, cfg, trajectory_stall=(1.0, 1.3))
    trajectory = FakeTrajectory()
    handled: list[int] = []
    handle = trajectory.handle
    trajectory.handle = lambda key, msg, t_ns: (handled.append(t_ns), handle(key, msg, t_ns))[1]
    rerun(cfg, [source], tmp_path, tmp_path / "new.mcap", cores=[FakePhase(), FakePeriod(), trajectory],
          progress=False)
    messages, _ = read_all(tmp_path / "new.mcap")
    mono0 = 10_000_000_000
    setpoints = sorted(json.loads(m.data)["stamp_ns"] - mono0 for m in messages if m.key.endswith("/setpoint"))
    inside = [t for t in setpoints if 1.0e9 < t < 1.3e9]
    assert not inside, f"{len(inside)} setpoints while the live service stalled"
    gap = max(b - a for a, b in itertools.pairwise(setpoints))
    assert 0.29e9 < gap < 0.33e9  # before it, a 50 Hz tick; after it, the tick at its end
    assert 1.3e9 in setpoints
    deferred = [t - mono0 for t in handled if t - mono0 == 1.3e9]
    assert len(deferred) > 2 * 0.3 * 100 * 0.9, "the phases of the window, handled at its end"
    assert not [t for t in handled if 1.0e9 < t - mono0 < 1.3e9]


def test_a_cycle_after_a_recorded_stall_is_excused_not_scored():
    """A CI run found it: the live trajectory service stalled at start; when it ran again it judged a
    joint state stale before its reader had handled the newer ones (each key its own reader), and
    restarted the cycle where the joint was. The re-run, taking inputs in time order, did not: 0.6 rad
    apart for 0.4 s, 0.053 rad RMS over 20 s. Which input a stalled service took first is not
    recorded: the pairs from its stall to a gait cycle after it are counted as excused, not scored."""
    from exo.offline import compare, excused_windows
    from shared.messages import JointSetpoint

    def setpoints(source: str, diverge: tuple[float, float]) -> list:
        out = []
        for i in range(300):  # 3 s at 100 Hz
            t = i / 100
            pos = 0.5 if diverge[0] <= t < diverge[1] else 0.1 * t
            out.append((int(t * 1e9), JointSetpoint(stamp_ns=int(t * 1e9), source=source, seq=i, leg="left",
                                                   joint="knee_flexion", position_rad=pos, velocity_rad_s=0.0)))
        return out

    key = keys.joint_setpoint("left", "knee_flexion")
    live = {key: setpoints("trajectory", (1.0, 1.4))}
    rerun = {key: setpoints("trajectory", (0.0, 0.0))}
    (plain,) = compare(live, rerun)
    assert plain.excused == 0 and plain.scored == 300 and plain.difference > 0.1
    # The stall 0.95-1.0 s and a 0.5 s cycle: the samples after 0.95 s and before 1.5 s excused, the
    # divergence among them.
    windows = excused_windows({"trajectory": [(int(0.95e9), int(1.0e9))]}, cycle_s=0.5)
    (excused,) = compare(live, rerun, windows)
    assert excused.excused == 54 and excused.scored == 246 and excused.difference == pytest.approx(0.0, abs=1e-9)
    # Another service's stall excuses nothing here; a stall elsewhere leaves the divergence scored.
    assert compare(live, rerun, excused_windows({"phase": [(int(0.95e9), int(1e9))]}, 0.5))[0].excused == 0
    (elsewhere,) = compare(live, rerun, excused_windows({"trajectory": [(int(2.0e9), int(2.05e9))]}, 0.5))
    assert elsewhere.excused == 54 and elsewhere.difference > 0.1


def test_offline_loop_with_one_core_matches_drive_offline(cfg, tmp_path):
    from exo.offline import load_inputs, run_cores
    from shared.service import drive_offline

    source = tmp_path / "run.mcap"
    _synthetic_recording(source, cfg, seconds=1.0)
    recorded, _offset, _ = load_inputs([source])
    inputs = [(r.t_ns, r.key, r.msg) for r in recorded if r.msg.source == "bridge"]
    ours = [(t, k, msgspec.to_builtins(m)) for t, _c, k, m, _p in run_cores([FakePhase(0.3)], inputs)]
    theirs = [(t, k, f) for t, k, f in drive_offline(FakePhase(0.3), inputs)]
    assert len(ours) == len(theirs) > 0
    assert [(t, k) for t, k, _ in ours] == [(t, k) for t, k, _ in theirs]
    assert all({f: m[f] for f in fields} == fields for (_, _, m), (_, _, fields) in zip(ours, theirs, strict=True))


def _real_cores_where_they_load(cfg):
    """Each service's real core where its module and model load here, else its stand-in."""
    from shared import processes

    cores, real = [], []
    for service, fake in zip(processes.model_services(), (FakePhase, FakePeriod, FakeTrajectory), strict=True):
        try:
            core = service.core_class()(cfg, cfg.resolve(cfg.models.dir))
            real.append(core.name)
        except (ImportError, RuntimeError):  # absent module, ModelLoadError
            core = fake()
        cores.append(core)
    return cores, real


def test_offline_rerun_with_the_real_cores_that_load(cfg, tmp_path):
    from exo.offline import rerun

    if not _real_cores_where_they_load(cfg)[1]:
        pytest.skip("no real service core loads here (models/ lacks trained artifacts)")
    source = tmp_path / "run.mcap"
    _synthetic_recording(source, cfg, seconds=3.0)
    outputs = []
    for name in ("a.mcap", "b.mcap"):
        cores, real = _real_cores_where_they_load(cfg)
        result = rerun(cfg, [source], cfg.resolve(cfg.models.dir), tmp_path / name, cores=cores, progress=False)
        outputs.append(_all_outputs(tmp_path / name))
    assert outputs[0] == outputs[1] and outputs[0], "the re-run must be deterministic and produce outputs"
    sources = {json.loads(data)["source"] for _t, _k, data in outputs[0]}
    assert set(real) <= sources, f"a real core produced nothing: {real} vs {sources}"
    assert result.inputs > 0


def _all_outputs(path):
    messages, _ = read_all(path)
    return [(m.log_time_ns, m.key, m.data) for m in messages]


REAL_CORES = all(importlib.util.find_spec(m) for m in ("services.phase.core", "services.period.core",
                                                        "services.trajectory.core"))


@pytest.mark.skipif(not REAL_CORES, reason="the phase/period/trajectory service cores are not all present yet")
def test_exo_replay_offline_with_the_real_cores(overrides, cfg, tmp_path):
    from exo.offline import OfflineError, build_cores

    try:
        build_cores(cfg, cfg.resolve(cfg.models.dir))
    except OfflineError as exc:
        pytest.skip(f"models not loadable here: {exc}")
    source = tmp_path / "run.mcap"
    _synthetic_recording(source, cfg, seconds=2.0)
    out = tmp_path / "new.mcap"
    done = run_exo(*set_args(overrides), "replay", str(source), "--offline", "--models",
                   str(cfg.resolve(cfg.models.dir)), "--out", str(out), "--json", str(tmp_path / "s.json"))
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["inputs"] > 0 and summary["outputs"] > 0 and out.exists()
    assert {"phase", "period", "trajectory"} == set(summary["cores"])


def test_exo_replay_offline_without_models_says_why(overrides, cfg, tmp_path):
    source = tmp_path / "run.mcap"
    _synthetic_recording(source, cfg, seconds=0.2)
    empty = tmp_path / "no-models"
    empty.mkdir()
    done = run_exo(*set_args(overrides), "replay", str(source), "--offline", "--models", str(empty),
                   "--out", str(tmp_path / "new.mcap"))
    assert done.returncode == 2
    assert "exo replay --offline:" in done.stderr and ("missing" in done.stderr or "not available" in done.stderr)
    assert "Traceback" not in done.stderr and not (tmp_path / "new.mcap").exists()


def test_offline_rerun_reruns_the_bridge_on_the_recorded_frames_with_the_recorded_calibration(cfg, tmp_path):
    """Issue 21: the bridge core re-runs on a recording's received frames and setpoints: it sends the
    setpoint frames (model angle + the recorded calibration's offset, on the encoders' bus) and
    publishes the states (encoder − offset), as the live bridge did."""
    from bridge_can import protocol
    from exo.offline import rerun
    from recorder.writer import RecordingWriter
    from shared.messages import CanFrames, JointSetpoint, encode

    mono0, offset_wall = 10_000_000_000, 1_700_000_000_000_000_000
    knee = ("left", "knee_flexion")
    meta = {"calibration": {"left_knee_flexion": "2.0", "source": "test", "calibrated_at": "now"}}
    path = tmp_path / "run.mcap"
    writer = RecordingWriter(path, cfg.record, meta, [], clock=lambda: (mono0 + offset_wall, mono0))
    writer.open_next()
    encoder = 0.5
    for i in range(200):  # 1 s: state frames at 200 Hz, batched per 10 ms as the bridge records them
        t = mono0 + i * 5_000_000
        states = [protocol.encode_state(cfg.node_id(leg, j), encoder, 0.0, 0, i % 16) for leg, j in keys.ALL_JOINTS]
        frames = [protocol.to_raw(f, t, protocol.frame_name(f.arbitration_id)) for f in states]
        batch = CanFrames(stamp_ns=t, source="bridge", seq=i, frames=frames)
        writer.write(t + 1_000_000 + offset_wall, keys.CAN_RX, encode(batch))
        sp = JointSetpoint(stamp_ns=t + 2_000_000, source="trajectory", seq=i, leg=knee[0], joint=knee[1],
                           position_rad=encoder - math.radians(2.0), velocity_rad_s=0.0)
        writer.write(t + 3_000_000 + offset_wall, keys.joint_setpoint(*knee), encode(sp))
    writer.close()
    result = rerun(cfg, [path], tmp_path, tmp_path / "new.mcap", cores=[FakePhase()], progress=False)
    assert "bridge" in result.cores
    messages, _ = read_all(tmp_path / "new.mcap")
    states = [json.loads(m.data) for m in messages if m.key == keys.joint_state(*knee)]
    assert len(states) >= 0.95 * min(200.0, cfg.bridge.state_publish_hz)  # 1 s of frames, decimated
    assert all(abs(s["position_rad"] - (encoder - math.radians(2.0))) < 2e-4 for s in states)
    node = cfg.node_id(*knee)
    sent = [f for m in messages if m.key == keys.CAN_TX for f in json.loads(m.data)["frames"]
            if protocol.classify(f["arbitration_id"]) == (protocol.FrameKind.SETPOINT, node)]
    tracking = [protocol.decode(can.Message(arbitration_id=f["arbitration_id"], data=bytes.fromhex(f["data_hex"]),
                                                  is_extended_id=False))
                for f in sent]
    tracking = [f.signals["position"] for f in tracking if protocol.MODE_NAMES[int(f.signals["mode"])] == "track"]
    assert len(tracking) >= 150, len(sent)
    assert all(abs(p - encoder) < 2e-4 for p in tracking), "the model angle + offset, on the bus"


def test_the_offline_benchmark_runs_the_registrys_cores():
    """`bench/bench_recorder.py --offline` (docs/benchmarks.md) on a short walk: it imported a table
    that issue 21 replaced by the registry, and nothing ran it."""
    from bench.bench_recorder import bench_offline

    result = bench_offline(2.0)
    assert result["outputs"] > 0 and result["realtime_factor"] > 0
    assert set(result["cores"]) == {"phase", "period", "trajectory"}
