"""PhaseCore driven directly, and the `exo service phase` process between real Zenoh sessions."""

from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from msgspec.structs import replace

from services.phase.core import PhaseCore
from services.phase.net import HIP_KNEE, ModelLoadError, circular_error
from services.phase.playback import cycle_splines, play_cycle
from shared import keys
from shared.config import Config
from shared.gaitdata import load_tables
from shared.messages import STATUS_ENCODER_FAULT, GaitPeriod, GaitPhase, JointState, decode, encode
from shared.node import Node
from tests.conftest import SCHREIBER, exo_cmd, needs_data, run_exo, set_args

RATE_HZ = 200.0


def cycle_messages(leg: str, joints: tuple[str, ...], reps: int = 3, t0_ns: int = 10**9):
    """(t_ns, JointState, true phase) of a real Schreiber cycle played `reps` times, hips before knee."""
    df = load_tables([SCHREIBER])
    spl = cycle_splines(df.iloc[[0]], HIP_KNEE)[0]
    stride = float(df["stride_time_s"].iloc[0])
    t, truth, angle, vel = play_cycle(spl, stride, RATE_HZ, reps)
    out = []
    for i in range(len(t)):
        t_ns = t0_ns + int(t[i] * 1e9)
        for k, joint in enumerate(HIP_KNEE):
            if joint in joints:
                msg = JointState(stamp_ns=t_ns, source="test", seq=i, leg=leg, joint=joint,
                                 position_rad=math.radians(angle[i, k]), velocity_rad_s=math.radians(vel[i, k]))
                out.append((t_ns, msg, truth[i]))
    return out, stride


@needs_data(SCHREIBER)
def test_core_steps_on_knee_samples_and_tracks_both_legs(cfg: Config) -> None:
    core = PhaseCore(cfg)
    assert core.handle(keys.GAIT_PERIOD, GaitPeriod(stamp_ns=1, source="t", seq=0, period_s=1.2, std_s=0.05,
                                                    prior_s=1.2, prior_std_s=0.05, speed_m_s=1.0), 1) == []
    left, stride = cycle_messages("left", HIP_KNEE)
    right, _ = cycle_messages("right", ("knee_flexion",))
    errors = {"left": [], "right": []}
    published = 0
    for (t_ns, msg, truth) in sorted(left + right, key=lambda m: m[0]):
        outputs = core.handle(keys.joint_state(msg.leg, msg.joint), msg, t_ns + 200_000)
        if msg.joint != "knee_flexion":
            assert outputs == []
            continue
        [(key, fields)] = outputs
        published += 1
        assert key == keys.gait_phase(msg.leg) and fields["input_stamp_ns"] == msg.stamp_ns
        GaitPhase(stamp_ns=t_ns, source="t", seq=0, **fields)  # satisfies the message contract
        if t_ns - 10**9 > 2 * stride * 1e9:
            assert fields["valid"]
            errors[msg.leg].append(circular_error(fields["phase"], truth))
    assert published == len(left) // 3 + len(right)
    for leg, errs in errors.items():
        assert np.sqrt(np.mean(np.square(errs))) < 0.05, leg
    assert core.estimators["left"].models.covering(set(HIP_KNEE))[0].joints == HIP_KNEE
    assert core.health()["state"] == "ok"

    # the knee goes silent: tick publishes invalid estimates and the health degrades
    silent_t = left[-1][0] + 10**9
    outputs = core.tick(silent_t)
    assert {k for k, _ in outputs} == {keys.gait_phase("left"), keys.gait_phase("right")}
    assert not any(f["valid"] for _, f in outputs)
    assert core.health()["state"] == "degraded"


@needs_data(SCHREIBER)
def test_a_stall_of_the_service_keeps_the_lock_a_silent_knee_breaks_it(cfg: Config) -> None:
    """A full run: the phase service stalled 31 ms, its tick then ran before the waiting samples and
    broke the track; the leg was held for the relock. The samples' own stamps decide: a backlog with
    continuous stamps keeps the lock, a knee silent for longer than `stale_after_ms` breaks it."""
    stall_ns = int(2 * cfg.phase.stale_after_ms * 1e6)

    def run(silent_knee: bool) -> tuple[list[dict], list[dict]]:
        core = PhaseCore(cfg)
        msgs, _ = cycle_messages("left", ("knee_flexion",), reps=4)
        half = len(msgs) * 3 // 4
        for t_ns, msg, _truth in msgs[:half]:
            core.handle("k", msg, t_ns)
        woke_ns = msgs[half - 1][0] + stall_ns
        ticked = [f for _k, f in core.tick(woke_ns)]
        after = msgs[half:] if not silent_knee else [m for m in msgs[half:] if m[0] > woke_ns]
        fields = []
        for t_ns, msg, _truth in after:  # the backlog first (processed late), then on time
            [(_, f)] = core.handle("k", msg, max(t_ns, woke_ns))
            fields.append(f)
        return ticked, fields

    ticked, backlog = run(silent_knee=False)
    assert ticked and not ticked[0]["valid"], "the stall is reported: no knee sample for stale_after_ms"
    on_time = backlog[len(backlog) // 4:]
    assert all(f["valid"] for f in on_time), "the backlog kept the lock: valid again once caught up"
    _ticked, resumed = run(silent_knee=True)
    assert not any(f["valid"] for f in resumed[:len(resumed) // 4]), "a real gap breaks the track: relock"


@needs_data(SCHREIBER)
def test_core_ignores_faulted_and_late_samples(cfg: Config) -> None:
    core = PhaseCore(cfg)
    msgs, _ = cycle_messages("left", ("knee_flexion",), reps=2)
    for t_ns, msg, _truth in msgs:
        core.handle("k", msg, t_ns)
    t_ns, msg, _ = msgs[-1]
    late = replace(msg, stamp_ns=t_ns + 5_000_000)
    [(_, fields)] = core.handle("k", late, t_ns + 5_000_000 + int(0.2e9))
    assert not fields["valid"] and core.counters["late_input"] == 1
    faulted = replace(msg, stamp_ns=t_ns + 10_000_000, status=STATUS_ENCODER_FAULT)
    [(_, fields)] = core.handle("k", faulted, t_ns + 10_000_000)
    assert not fields["valid"] and core.counters["faulted:knee_flexion"] == 1


def test_missing_or_corrupt_model_is_a_clear_error(cfg: Config, tmp_path: Path, overrides) -> None:
    with pytest.raises(ModelLoadError, match="missing"):
        PhaseCore(cfg, model_dir=tmp_path)
    (tmp_path / "phase.pt").write_bytes(b"not a model")
    with pytest.raises(ModelLoadError, match="bad magic"):
        PhaseCore(cfg, model_dir=tmp_path)
    result = run_exo(*set_args({**overrides, "models.dir": str(tmp_path)}), "service", "phase", "--duration", "5",
                     timeout=60)
    assert result.returncode == 2
    assert "cannot start" in result.stderr and "phase.pt" in result.stderr


@needs_data(SCHREIBER)
def test_service_process_publishes_phase_that_tracks_a_real_cycle(router, cfg: Config, overrides) -> None:
    msgs, stride = cycle_messages("left", HIP_KNEE, reps=4, t0_ns=0)
    child = subprocess.Popen(exo_cmd(*set_args(overrides), "service", "phase", "--duration", "40"),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        with Node("tester", cfg) as node:
            received: list[GaitPhase] = []
            node.subscribe(keys.gait_phase("left"), lambda m, k: received.append(m))
            alive = set()
            node.session.liveliness().declare_subscriber(
                keys.ALL_ALIVE, lambda s: alive.add(str(s.key_expr)), history=True)
            deadline = time.monotonic() + 30
            while keys.alive("phase") not in alive and time.monotonic() < deadline:
                time.sleep(0.05)
            assert keys.alive("phase") in alive, "phase service never came up"
            raw = {j: node.session.declare_publisher(keys.joint_state("left", j)) for j in HIP_KNEE}
            time.sleep(0.3)
            truth_by_stamp = {}
            start = time.monotonic_ns()
            for t_rel, msg, truth in msgs:  # real time: stamps are this host's CLOCK_MONOTONIC
                while time.monotonic_ns() - start < t_rel:
                    time.sleep(0.0005)
                now = time.monotonic_ns()
                stamped = replace(msg, stamp_ns=now)
                truth_by_stamp[now] = truth + (now - start - t_rel) / 1e9 / stride  # phase at the real stamp
                raw[msg.joint].put(encode(stamped))
            time.sleep(0.5)
    finally:
        child.terminate()
        _, err = child.communicate(timeout=15)
    assert child.returncode == 0, err[-2000:]
    assert all(isinstance(m, GaitPhase) and m.source == "phase" for m in received)
    stepped = [m for m in received if m.input_stamp_ns is not None]
    knee_count = len(msgs) // 3
    assert len(stepped) > 0.9 * knee_count, f"{len(stepped)} phase messages for {knee_count} knee samples"
    assert any(not m.valid and m.input_stamp_ns is None for m in received), "silent knee not reported by tick"
    late = [m for m in stepped if m.input_stamp_ns - start > 2 * stride * 1e9]
    # Locked after two strides. A sample delivered later than stale_after_ms is published invalid
    # on purpose; one such scheduling hiccup of the test's own publisher must not fail the test.
    assert late and sum(m.valid for m in late) >= 0.98 * len(late), f"{sum(not m.valid for m in late)} invalid"
    err = circular_error([m.phase for m in late], [truth_by_stamp[m.input_stamp_ns] % 1.0 for m in late])
    assert np.sqrt(np.mean(err**2)) < 0.06
    decode(GaitPhase, encode(late[-1]))
