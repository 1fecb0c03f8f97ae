"""The streaming phase estimator: circular error, post-filter, cycle counting, invalid inputs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from sklearn.base import clone

from services.phase.estimator import StreamingPhaseEstimator
from services.phase.evaluate import stream_cycle
from services.phase.model import PhaseRegressor
from services.phase.net import HIP_KNEE, KNEE_ONLY, ModelLoadError, PhaseModelSet, circular_error, load_model_set
from services.phase.playback import CycleSplines, close_cycle, cycle_splines, play_cycle
from shared.config import load_config
from shared.gaitdata import load_tables
from tests.conftest import MOISSENET, SCHREIBER, needs_data

CFG = load_config(environ={})


@pytest.fixture(scope="module")
def models() -> PhaseModelSet:
    return load_model_set(CFG.model_path("phase"))[0]


@pytest.fixture(scope="module")
def schreiber_cycles():
    df = load_tables([SCHREIBER])
    return df, cycle_splines(df, HIP_KNEE)


def knee_only(models: PhaseModelSet) -> PhaseModelSet:
    return PhaseModelSet({KNEE_ONLY: models.select(KNEE_ONLY)})


def test_circular_error_has_no_boundary() -> None:
    assert circular_error(0.99, 0.01) == pytest.approx(-0.02)
    assert circular_error(0.01, 0.99) == pytest.approx(0.02)
    assert circular_error(0.3, 0.8) == pytest.approx(-0.5)
    assert np.all(np.abs(circular_error(np.linspace(0, 1, 50), np.linspace(0, 1, 50))) < 1e-12)


def test_cycle_splines_are_closed_and_periodic() -> None:
    curve = np.sin(np.linspace(0, 2 * np.pi, 101)) * 20 + np.linspace(0, 3, 101)  # 3° mismatch at the ends
    closed = close_cycle(curve)
    assert closed[0] == pytest.approx(closed[-1])
    spl = CycleSplines({"knee_flexion": curve}, (0.1,))
    eps = 1e-6
    assert spl.angle(np.array([1 - eps]))[0, 0] == pytest.approx(spl.angle(np.array([0.0]))[0, 0], abs=1e-3)
    assert spl.slope(np.array([1 - eps]))[0, 0] == pytest.approx(spl.slope(np.array([0.0]))[0, 0], abs=1e-2)
    # the EMA lags a sine by atan(2π τ) and shrinks it by 1/sqrt(1 + (2π τ)²)
    ema = spl.ema(np.linspace(0, 1, 400, endpoint=False))[:, 0]
    assert np.ptp(ema) == pytest.approx(np.ptp(closed) / math.hypot(1, 2 * np.pi * 0.1), rel=0.05)


def test_regressor_follows_the_estimator_api() -> None:
    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 1, 2000)
    X = np.column_stack([np.cos(2 * np.pi * phase), np.sin(2 * np.pi * phase)]) * 10
    model = PhaseRegressor(hidden=(16,), epochs=15, lr=1e-2)
    assert clone(model).get_params()["hidden"] == (16,)
    with pytest.raises(ValueError, match="fitted"):
        model.predict(X)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        clone(model).fit(X, phase + 1)
    model.fit(X, phase)
    assert -model.score(X, phase) < 0.03  # circular RMSE in cycles, including across 0/1
    assert hasattr(model, "weights_") and model.predict(X).min() >= 0 and model.predict(X).max() < 1


def test_corrupt_or_wrong_artifact_is_refused(tmp_path: Path) -> None:
    good = CFG.model_path("phase").read_bytes()
    bad = tmp_path / "phase.pt"
    bad.write_bytes(good[:-100])
    with pytest.raises(ModelLoadError, match="checksum"):
        load_model_set(bad)
    with pytest.raises(ModelLoadError, match="missing"):
        load_model_set(tmp_path / "absent.pt")


def test_shipped_baseline_gpr_is_unpickled_only_when_asked_for() -> None:
    models, header = load_model_set(CFG.model_path("phase"))
    assert header["version"] == 3 and all(net.centre is not None for net in models.nets.values())  # centred
    assert all(isinstance(b, bytes) for b in models._baselines.values())  # what the service holds
    gpr = models.baseline("knee_flexion")
    assert models.baseline("knee_flexion") is gpr  # unpickled once
    estimate = gpr.predict(np.array([[5.0, 100.0], [60.0, -300.0]]))
    assert np.all((estimate >= 0) & (estimate <= 100)), estimate  # phase in % (the thesis' linear target)
    assert models.baseline("no_such_set") is None
    broken = PhaseModelSet(models.nets, {"knee_flexion": b"not a pickle"})
    with pytest.raises(ModelLoadError, match="retrain"):
        broken.baseline("knee_flexion")


@needs_data(SCHREIBER)
@pytest.mark.parametrize("joints", [KNEE_ONLY, HIP_KNEE], ids=["knee_only", "hip_knee"])
def test_tracks_real_cycles_with_knee_only_and_all_joints(models, schreiber_cycles, joints) -> None:
    df, _ = schreiber_cycles
    subset = models if joints == HIP_KNEE else knee_only(models)
    errors = []
    for i in range(0, len(df), 9):
        spl = cycle_splines(df.iloc[[i]], joints)[0]
        result = stream_cycle(subset, CFG, spl, float(df["stride_time_s"].iloc[i]))
        assert result["valid"].all()
        errors.append(result["error"])
    rmse = np.sqrt(np.mean(np.concatenate(errors) ** 2))
    assert rmse < 0.05, f"{'+'.join(joints)}: circular RMSE {rmse:.3f} cycles"


def run_stream(est: StreamingPhaseEstimator, spl: CycleSplines, stride: float, reps: int = 4, hz: float = 100.0):
    t, truth, angle, vel = play_cycle(spl, stride, hz, reps)
    outs = []
    for i in range(len(t)):
        t_ns = int(t[i] * 1e9)
        outs.append(est.update(t_ns, {j: (math.radians(angle[i, k]), math.radians(vel[i, k]), t_ns)
                                      for k, j in enumerate(spl.joints)}))
    return t, truth, outs


@needs_data(SCHREIBER)
def test_phase_is_monotone_resets_at_new_cycle_and_counts_cycles(models, schreiber_cycles) -> None:
    df, splines = schreiber_cycles
    stride = float(df["stride_time_s"].iloc[0])
    est = StreamingPhaseEstimator(models, CFG)
    est.set_period(stride * 1.08)  # a period prior 8 % off: the estimator's cadence must absorb it
    _t, truth, outs = run_stream(est, splines[0], stride, reps=5)  # the first lock waits a period
    valid = [o for o in outs if o.valid]
    phases = np.array([o.phase for o in valid])
    steps = np.diff(phases)
    wraps = (phases[:-1] > 0.8) & (phases[1:] < 0.2)
    assert np.all((steps >= 0) | wraps), "published phase moved backwards"
    assert np.all(steps[~wraps] < 0.05), "a forward jump outside a reset"
    assert 3 <= wraps.sum() <= 4
    # the first heel strike ends the cycle walked while the estimator warmed up (moving all along)
    assert outs[-1].cycle == wraps.sum()
    first = next(o for o in outs if o.cycle == 1)
    assert first.last_cycle_s is None  # its duration is unknown: the period service skips it
    assert outs[-1].last_cycle_s == pytest.approx(stride, rel=0.05)
    assert est.period_s == pytest.approx(stride, rel=0.05)
    # no boundary error: near 0/100 % the estimate is close on the circle
    last = slice(len(outs) - len(outs) // 4, len(outs))
    err = circular_error([o.phase for o in outs[last]], truth[last])
    near = (truth[last] < 0.05) | (truth[last] > 0.95)
    assert np.abs(err[near]).max() < 0.06


def steady(t_s: float, pos_deg: float = 5.0, vel_deg_s: float = 0.0, joints=("knee_flexion",)):
    t_ns = int(t_s * 1e9)
    return t_ns, {j: (math.radians(pos_deg), math.radians(vel_deg_s), t_ns) for j in joints}


def walked_two_cycles(models, schreiber_cycles):
    """An estimator after two cycles of the first Schreiber stride (hip and knee): (est, t, outputs)."""
    df, splines = schreiber_cycles
    stride = float(df["stride_time_s"].iloc[0])
    est = StreamingPhaseEstimator(models, CFG)
    est.set_period(stride)
    t, _truth, outs = run_stream(est, splines[0], stride, reps=2)
    return est, t, outs


def test_invalid_when_standing_still(models) -> None:
    est = StreamingPhaseEstimator(models, CFG)
    outs = [est.update(*steady(i / 100)) for i in range(200)]
    assert not any(o.valid for o in outs)
    assert outs[-1].reason == "standing"


@needs_data(SCHREIBER)
def test_stops_and_restarts_with_the_pilot(models, schreiber_cycles) -> None:
    est, t, outs = walked_two_cycles(models, schreiber_cycles)
    assert outs[-1].valid
    held = [est.update(*steady(t[-1] + 0.01 * (i + 1), 5.0, 0.0, HIP_KNEE)) for i in range(300)]
    assert not held[-1].valid and held[-1].reason == "standing"
    assert held[-1].cycle == outs[-1].cycle  # a stop is not a completed cycle


@needs_data(SCHREIBER)
def test_invalid_on_stale_nan_and_out_of_range_inputs(models, schreiber_cycles) -> None:
    est, t, outs = walked_two_cycles(models, schreiber_cycles)
    assert outs[-1].valid and outs[-1].inputs == HIP_KNEE
    t_ns = int((t[-1] + 0.01) * 1e9)
    pos, vel = math.radians(20.0), math.radians(50.0)
    fresh = {"hip_flexion": (0.2, 0.5, t_ns), "hip_abduction": (0.0, 0.1, t_ns), "knee_flexion": (pos, vel, t_ns)}

    stale_hips = {**fresh, "hip_flexion": (0.2, 0.5, t_ns - 10**9), "hip_abduction": (0.0, 0.1, t_ns - 10**9)}
    assert est.update(t_ns, stale_hips).inputs == KNEE_ONLY  # falls back to the knee-only model
    stale_knee = {**fresh, "knee_flexion": (pos, vel, t_ns - int(0.2e9))}
    out = est.update(t_ns + 10**7, stale_knee)
    assert not out.valid and out.reason == "stale"
    for bad in [(math.nan, vel), (pos, math.inf), (math.radians(200.0), vel), (pos, math.radians(5000.0))]:
        out = est.update(t_ns + 2 * 10**7, {**fresh, "knee_flexion": (*bad, t_ns + 2 * 10**7)})
        assert not out.valid and out.reason == "invalid_input", bad
    assert 0.0 <= out.phase < 1.0


@needs_data(MOISSENET)
def test_knee_only_table_works_end_to_end(models) -> None:
    df = load_tables([MOISSENET])
    df = df[df["speed_m_s"].between(0.9, 1.3)].iloc[::300]  # slow walking is the weak regime: see docs/phase.md
    splines = cycle_splines(df, KNEE_ONLY)
    result = stream_cycle(models, CFG, splines[0], float(df["stride_time_s"].iloc[0]))
    assert result["valid"].all() and np.sqrt(np.mean(result["error"] ** 2)) < 0.06


def test_running_mean_is_the_cycle_mean_once_a_window_is_full() -> None:
    from services.phase.estimator import RunningMean

    rm, dt, period = RunningMean(), 0.002, 1.2
    for i in range(int(0.5 * period / dt)):
        rm.add(7.0 + 20 * math.sin(2 * math.pi * i * dt / period), dt, period)
    assert rm.mean(period) is None  # half a window: no cycle mean yet
    for i in range(int(0.5 * period / dt), int(3.3 * period / dt)):
        rm.add(7.0 + 20 * math.sin(2 * math.pi * i * dt / period), dt, period)
    assert rm.mean(period) == pytest.approx(7.0, abs=0.05)


def _centred_set(centre: np.ndarray | None) -> PhaseModelSet:
    from services.phase.net import PhaseNet

    rng = np.random.default_rng(1)
    weights = [rng.normal(0, 0.3, (8, 5)), rng.normal(0, 0.3, (2, 8))]
    return PhaseModelSet({KNEE_ONLY: PhaseNet(KNEE_ONLY, weights, [np.zeros(8), np.zeros(2)], (0.08, 0.2), centre)})


def test_centred_model_sees_no_constant_offset_after_one_period() -> None:
    """The network input of a centred sub-model is the same with the knee 10° off, once the estimator has
    walked one period (running cycle mean); an uncentred one sees the offset as it is."""
    stride = 1.1
    knee = 30 - 28 * np.cos(2 * np.pi * np.linspace(0, 1, 101)) + 5 * np.sin(4 * np.pi * np.linspace(0, 1, 101))
    centre = np.array([[25.0, 8.0]])  # level = 25 + 8 log T
    for centred, expect_shift in ((centre, 0.0), (None, 10.0)):
        models = _centred_set(centred)
        inputs = []
        for offset in (0.0, 10.0):
            est = StreamingPhaseEstimator(models, CFG)
            est.set_period(stride)
            spl = CycleSplines({"knee_flexion": knee + offset})
            t, _, angle, velocity = play_cycle(spl, stride, 200.0, 3)
            for i in range(len(t)):
                est.update(int(t[i] * 1e9), {"knee_flexion": (math.radians(angle[i, 0]),
                                                              math.radians(velocity[i, 0]), int(t[i] * 1e9))})
            inputs.append(est._features(models.select(KNEE_ONLY), {"knee_flexion": (angle[-1, 0], velocity[-1, 0])},
                                        est.period_s))
        angles = np.array([0, 2, 3])  # angle and its two EMAs (the filter's own period differs a little)
        np.testing.assert_allclose(inputs[1][angles] - inputs[0][angles], expect_shift, atol=0.5)
        if centred is not None:  # centred on the population level at this period (a random net's cadence
            # is 5 % off the true one here: the running window then misses the mean by ~1.5°)
            mean = CycleSplines({"knee_flexion": knee}).angle(np.linspace(0, 1, 200, endpoint=False)).mean()
            level = 25.0 + 8.0 * math.log(est.period_s)
            assert inputs[1][0] == pytest.approx(angle[-1, 0] - (mean + 10.0) + level, abs=2.0)


def test_version_2_phase_artifacts_still_load_as_uncentred(tmp_path: Path, models: PhaseModelSet) -> None:
    from shared.artifact import save_artifact

    net = models.select(KNEE_ONLY)
    payload = {"ema_taus": list(net.ema_taus), "baselines": {},
               "sets": {"knee_flexion": {"joints": ["knee_flexion"], "weights": net.weights, "biases": net.biases}}}
    save_artifact(tmp_path / "phase.pt", "phase", 2, payload, {})
    loaded, header = load_model_set(tmp_path / "phase.pt")
    assert header["version"] == 2 and loaded.select(KNEE_ONLY).centre is None
    save_artifact(tmp_path / "phase.pt", "phase", 1, payload, {})
    with pytest.raises(ModelLoadError, match="version 1"):
        load_model_set(tmp_path / "phase.pt")


def test_centred_model_locks_after_one_period_then_after_a_stop_at_once() -> None:
    """The first lock waits for a full running window (a lock on uncentred angles can stick to a wrong
    phase); after a stop the offset measured on the walk before is used, so re-acquisition takes the
    usual warm-up (0.4 periods), not a whole period."""
    stride = 1.1
    grid = np.linspace(0, 1, 101)
    spl = CycleSplines({"knee_flexion": 30 - 28 * np.cos(2 * np.pi * grid) + 10.0})
    est = StreamingPhaseEstimator(_centred_set(np.array([[25.0, 8.0]])), CFG)
    est.set_period(stride)

    def first_valid(t0_s: float) -> float:
        t, _, angle, velocity = play_cycle(spl, stride, 200.0, 2)
        for i in range(len(t)):
            stamp = int((t0_s + t[i]) * 1e9)
            out = est.update(stamp, {"knee_flexion": (math.radians(angle[i, 0]), math.radians(velocity[i, 0]), stamp)})
            if out.valid:
                return float(t[i])
        return math.inf

    assert 0.95 * stride <= first_valid(0.0) < 1.2 * stride
    for k in range(200):  # stand still for 1 s: invalid, the running window is cleared
        stamp = int((10.0 + k * 0.005) * 1e9)
        assert not est.update(stamp, {"knee_flexion": (math.radians(12.0), 0.0, stamp)}).valid or k < 100
    assert first_valid(11.0) < 0.6 * stride


def _cycle(truth: np.ndarray, error: np.ndarray) -> dict[str, np.ndarray]:
    phase = np.mod(truth + error, 1.0)
    return {"truth": truth, "phase": phase, "valid": np.ones(len(truth), bool), "latency_ns": np.zeros(len(truth)),
            "error": circular_error(phase, truth)}


def test_a_lead_is_told_apart_from_the_rest_of_the_error():
    """Issue 37: a cycle estimated 2 % ahead throughout is a bias of +2 % and no other error; cycles
    1 % and 3 % ahead are a bias of 2 % that spreads 1 %; noise on top is what remains debiased."""
    from services.phase.evaluate import summarize

    truth = np.linspace(0.0, 1.0, 110, endpoint=False)
    ahead = summarize([_cycle(truth, np.full(len(truth), 0.02))])
    assert ahead["bias_pct"] == pytest.approx(2.0) and ahead["rmse_debiased_pct"] == pytest.approx(0.0, abs=1e-9)
    assert ahead["rmse_pct"] == pytest.approx(2.0) and ahead["bias_sd_pct"] == pytest.approx(0.0, abs=1e-9)
    behind_the_wrap = summarize([_cycle(np.mod(truth + 0.99, 1.0), np.full(len(truth), -0.02))])  # 0.97 vs 0.01
    assert behind_the_wrap["bias_pct"] == pytest.approx(-2.0)
    noise = np.random.default_rng(0).normal(0.0, 0.005, len(truth))
    spread = summarize([_cycle(truth, 0.01 + noise - noise.mean()), _cycle(truth, 0.03 + noise - noise.mean())])
    assert spread["bias_pct"] == pytest.approx(2.0) and spread["bias_sd_pct"] == pytest.approx(1.0)
    assert spread["rmse_debiased_pct"] == pytest.approx(100 * np.std(noise), rel=1e-6)


def test_the_online_ema_is_the_continuous_one_the_networks_were_trained_on():
    """Issue 37: the history features are trained as continuous EMAs of the cycle; the online update
    must match them, not lead by half a sample (the usual `y += a (x - y)` does: 0.45 % of a 1.1 s
    cycle at 100 Hz)."""
    from services.phase.estimator import ema_step
    from services.phase.playback import ema_of_cycle

    period, tau_cycles, rate = 1.1, 0.08, 100.0
    n = round(period * rate)
    t = np.arange(5 * n) / rate
    x = 20 * np.sin(2 * np.pi * t / period) + 5 * np.sin(4 * np.pi * t / period)
    decay, gain, slope = ema_step(1.0 / (rate * tau_cycles * period))
    y = np.empty_like(x)
    y[0] = x[0]
    for i in range(1, len(x)):
        y[i] = decay * y[i - 1] + gain * x[i] - slope * (x[i] - x[i - 1])
    grid = np.linspace(0.0, 1.0, 101)
    curve = 20 * np.sin(2 * np.pi * grid) + 5 * np.sin(4 * np.pi * grid)
    exact = np.interp(np.mod(t[-n:] / period, 1.0), grid, ema_of_cycle(curve, tau_cycles))
    assert np.max(np.abs(y[-n:] - exact)) < 0.05  # degrees, of a 25 deg signal (the grid's interpolation)
    held = np.empty_like(x)  # the sample-and-hold update: half a sample ahead
    held[0] = x[0]
    for i in range(1, len(x)):
        held[i] = held[i - 1] + (1 - decay) * (x[i] - held[i - 1])
    assert np.max(np.abs(held[-n:] - exact)) > 0.4
