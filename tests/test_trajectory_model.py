"""Key-point network (estimator contract, validity by construction), data preparation, training
pipeline, artifact loading and the `exo eval` contract — on a small synthetic table, plus the shipped
model on the real data where both are present."""

from __future__ import annotations

import pickle

import numpy as np
import pandas as pd
import pytest
from conftest import SCHREIBER, needs_data
from helpers.trajectory_fixture import synthetic_table, write_table
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.model_selection import GridSearchCV, GroupKFold

from services.trajectory import train as train_mod
from services.trajectory.data import (
    cycles,
    history_noise,
    history_offsets,
    history_partners,
    impute_anthropometrics,
    training_anchor_phases,
    with_anchors,
)
from services.trajectory.evaluate import evaluate
from services.trajectory.generator import FORMAT_VERSION, KIND, TrajectoryModel
from services.trajectory.keypoints import KeypointSpline
from services.trajectory.model import FEATURES, KeypointRegressor
from services.trajectory.net import ANCHOR_PHASE
from shared.artifact import ModelLoadError, save_artifact
from shared.gaitdata import load_tables


@pytest.fixture(scope="module")
def knee():
    table = synthetic_table()
    table["subject_key"] = table["dataset"] + "/" + table["subject_id"]
    table["is_group_mean"] = False
    c = cycles(table, "knee_flexion")
    X, y, _ = with_anchors(c, training_anchor_phases(len(c), 8, np.random.default_rng(0)))
    return c, X, y


def assert_valid(kp: np.ndarray) -> None:
    assert kp.shape[1:] == (12, 2)
    assert np.isfinite(kp).all()
    assert np.all(kp[:, 0, 0] == 0.0) and np.all(kp[:, -1, 0] == 1.0)
    assert np.all(np.diff(kp[:, :, 0], axis=1) > 0), "phases must rise strictly"
    assert np.array_equal(kp[:, 0, 1], kp[:, -1, 1]), "the cycle must close"


def test_estimator_contract_and_grid_search_with_group_kfold(knee):
    c, X, y = knee
    est = KeypointRegressor(hidden=(8,), epochs=2, batch_size=64)
    assert est.get_params()["hidden"] == (8,) and clone(est).get_params() == est.get_params()
    with pytest.raises(NotFittedError):
        est.predict(X)
    groups = np.repeat(c.groups, 8)
    search = GridSearchCV(est, {"lr": [1e-3, 3e-3]}, cv=GroupKFold(3))
    search.fit(X, y.reshape(len(y), -1), groups=groups)
    assert set(search.cv_results_["params"][0]) == {"lr"}
    assert np.isfinite(search.cv_results_["mean_test_score"]).all()
    assert_valid(search.best_estimator_.predict(X))


def test_outputs_valid_by_construction_even_far_outside_the_data(knee):
    _, X, y = knee
    est = KeypointRegressor(hidden=(16, 16), epochs=3, seed=3).fit(X, y)
    wild = X.copy()
    wild[:, FEATURES.index("speed_m_s")] = np.linspace(-50, 50, len(X))
    wild[:, FEATURES.index("anchor_angle_rad")] = np.linspace(-30, 30, len(X))
    assert_valid(est.predict(X))
    assert_valid(est.predict(wild))


def test_fit_learns_and_numpy_export_matches(knee):
    _, X, y = knee
    est = KeypointRegressor(hidden=(32, 32), epochs=40, lr=3e-3, seed=0).fit(X, y)
    assert est.loss_curve_[-1] < 0.5 * est.loss_curve_[0]
    pred = est.predict(X)
    mean_err = np.abs(y[:, :, 1] - y[:, :, 1].mean(axis=0)).mean()
    assert np.abs(pred[:, :, 1] - y[:, :, 1]).mean() < 0.6 * mean_err, "no better than the mean key points"
    net = pickle.loads(pickle.dumps(est.export()))
    np.testing.assert_allclose(net.predict(X), pred)
    assert not net.prior_only
    for i in (0, 1, 0):  # one row at a time (the control path, speed prior kept per speed) = batched
        np.testing.assert_allclose(net.predict(X[i:i + 1]), pred[i:i + 1])
    bad = np.repeat(X[:1], 3, axis=0)
    bad[:, ANCHOR_PHASE] = (np.inf, -np.inf, np.nan)  # non-finite: NaN key points (the safety filter's), no error
    for i in range(3):
        np.testing.assert_array_equal(net.predict(bad[i:i + 1]), net.predict(bad)[i:i + 1])
    # same seed, same result
    again = KeypointRegressor(hidden=(32, 32), epochs=40, lr=3e-3, seed=0).fit(X, y)
    np.testing.assert_allclose(again.predict(X), pred)


def test_input_validation_names_the_problem(knee):
    _, X, y = knee
    with pytest.raises(ValueError, match="7 columns"):
        KeypointRegressor(epochs=1).fit(X[:, :5], y)
    bad = X.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        KeypointRegressor(epochs=1).fit(bad, y)
    swapped = y.copy()
    swapped[0, [3, 4], 0] = swapped[0, [4, 3], 0]
    with pytest.raises(ValueError, match="rise strictly"):
        KeypointRegressor(epochs=1).fit(X, swapped)


def test_missing_height_mass_are_imputed_from_leg_length_and_bmi():
    df = pd.DataFrame({"height_m": [1.70, 1.80, np.nan], "mass_kg": [70.0, 80.0, np.nan],
                       "leg_length_m": [0.80, 0.85, 0.90], "bmi_kg_m2": [24.2, 24.7, 25.0]})
    out, n = impute_anthropometrics(df)
    ratio = np.median([1.70 / 0.80, 1.80 / 0.85])
    assert n == 1
    assert out.loc[2, "height_m"] == pytest.approx(0.90 * ratio)
    assert out.loc[2, "mass_kg"] == pytest.approx(25.0 * (0.90 * ratio) ** 2)
    assert out.loc[0, "height_m"] == 1.70


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The real training pipeline on the synthetic table, search and epochs cut to test size."""
    from shared.config import load_config

    tmp = tmp_path_factory.mktemp("train")
    mp = pytest.MonkeyPatch()
    mp.setattr(train_mod, "SEARCH", {"small": [{}, {"weight_decay": 1e-2}], "large": [{}]})
    mp.setattr(train_mod, "BASELINE_PARAMS", {**train_mod.BASELINE_PARAMS, "epochs": 3, "hidden": (16,)})
    mp.setattr(train_mod, "N_SPLITS", 3)
    cfg = load_config(environ={})
    table = write_table(tmp / "synthetic.parquet")
    summary = train_mod.train([table], tmp / "models", tmp / "report", cfg, seed=0)
    mp.undo()
    return tmp, cfg, table, summary


def test_training_writes_artifact_report_and_leave_subjects_out_metrics(trained):
    tmp, cfg, _, summary = trained
    assert (tmp / "models" / "trajectory.pt").exists()
    for joint in ("hip_flexion", "hip_abduction", "knee_flexion"):
        loso = summary["leave_subjects_out"][joint]
        assert loso["n"] == 6 * 6 * 4 and 0 < loso["rel_rmse_mean"] <= loso["rel_rmse_max"]
        assert loso["unsafe"] == 0
        assert summary["chosen"][joint]["anchor_gain"] in train_mod.ANCHOR_GAINS
        # each synthetic person is offset from the population: conditioning on the current position
        # removes that, so out of fold the model must beat the speed-matched population mean
        assert loso["rel_rmse_mean"] < loso["baseline_population_mean"]["rel_rmse_mean"]
    report = tmp / "report"
    assert (report / "trajectory_report.json").exists() and (report / "train.log").read_text().count("chosen") == 3
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert "loss_curves.png" in pngs and "knee_flexion_oof_cycles.png" in pngs
    assert "hip_flexion_oof_error_by_subject.png" in pngs and "hip_abduction_oof_error_vs_speed.png" in pngs
    for joint, by_shift in summary_shifted(tmp, cfg).items():
        assert set(by_shift) == {"none", "-10deg", "+10deg"}, joint
        for name, r in by_shift.items():
            assert r["unsafe"] == 0 and r["first_cycle"]["unsafe"] == 0 and r["n"] == 144, (joint, name)
        # out of fold, a 10° offset costs a first cycle more than one conditioned on its last cycle
        gap = by_shift["+10deg"]["first_cycle"]["rel_rmse_mean"] - by_shift["none"]["first_cycle"]["rel_rmse_mean"]
        assert by_shift["+10deg"]["rel_rmse_mean"] - by_shift["none"]["rel_rmse_mean"] < gap, joint
    model = TrajectoryModel.load(tmp / "models" / "trajectory.pt", cfg)
    assert model.meta["leave_subjects_out"]["knee_flexion"]["n"] == 144
    assert "exo train trajectory" in model.meta["command"]


def summary_shifted(tmp, cfg) -> dict:
    return TrajectoryModel.load(tmp / "models" / "trajectory.pt", cfg).meta["leave_subjects_out_shifted"]


def test_evaluate_contract_and_absent_joints(trained, tmp_path):
    tmp, cfg, table, _ = trained
    df = load_tables([table])
    result = evaluate(df, tmp / "models", cfg, tmp_path / "plots")
    for joint in ("hip_flexion", "hip_abduction", "knee_flexion"):
        r = result[joint]
        assert {"n", "rel_rmse_mean", "rel_rmse_p95", "rel_rmse_max", "unsafe", "fallbacks"} <= set(r)
        assert r["n"] == 36 * 4 and r["unsafe"] == 0
        assert "rel_rmse_mean" in r["baseline_population_mean"] and "rel_rmse_mean" in r["baseline_linear"]
        assert r["first_cycle"]["n"] == r["n"] and r["first_cycle"]["unsafe"] == 0
        assert np.isfinite(r["rel_rmse_mean_within_limits"])
        assert set(r["leave_subjects_out_shifted"]) == {"none", "-10deg", "+10deg"}
    assert (tmp_path / "plots" / "knee_flexion_cycles.png").exists()
    knee_only = df.copy()
    knee_only["hip_flexion_deg"] = [np.full(101, np.nan)] * len(df)
    knee_only["hip_abduction_deg"] = [np.full(101, np.nan)] * len(df)
    result = evaluate(knee_only, tmp / "models", cfg, None)
    assert result["hip_flexion"]["n"] == 0 and result["hip_abduction"]["n"] == 0 and result["knee_flexion"]["n"] > 0
    assert result["knee_flexion"]["subjects_seen_in_training"] == 1.0 and "in-sample" in result["knee_flexion"]["note"]
    # persons the model never saw: the share drops, and the figures split into seen / unseen
    mixed = df.copy()
    first = mixed["subject_id"] == mixed["subject_id"].iloc[0]
    mixed.loc[first, "subject_id"] = "stranger"
    mixed["subject_key"] = mixed["dataset"] + "/" + mixed["subject_id"]
    r = evaluate(mixed, tmp / "models", cfg, None)["knee_flexion"]
    assert 0 < r["subjects_seen_in_training"] < 1 and r["persons"] - r["persons_seen"] == 1
    assert r["seen"]["n"] + r["unseen"]["n"] == r["n"] and "`unseen`" in r["note"]


def test_missing_corrupt_and_incompatible_artifacts_fail_clearly(trained, tmp_path):
    tmp, cfg, _, _ = trained
    with pytest.raises(ModelLoadError, match="missing"):
        TrajectoryModel.load(tmp_path / "nope.pt", cfg)
    good = (tmp / "models" / "trajectory.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(good[:-100])
    with pytest.raises(ModelLoadError, match=r"corrupt|checksum"):
        TrajectoryModel.load(tmp_path / "cut.pt", cfg)
    save_artifact(tmp_path / "old.pt", KIND, FORMAT_VERSION + 1, {}, {})
    with pytest.raises(ModelLoadError, match="version"):
        TrajectoryModel.load(tmp_path / "old.pt", cfg)
    odd = {"features": list(FEATURES), "joints": {"knee_flexion": {}}}
    save_artifact(tmp_path / "odd.pt", KIND, FORMAT_VERSION, odd, {})
    with pytest.raises(ModelLoadError, match="incompatible"):
        TrajectoryModel.load(tmp_path / "odd.pt", cfg)


@needs_data(SCHREIBER)
def test_shipped_model_on_real_hips_is_safe_and_beats_the_population_mean():
    from shared.config import load_config

    cfg = load_config(environ={})
    if not cfg.model_path("trajectory").exists():
        pytest.skip("models/trajectory.pt not shipped yet")
    result = evaluate(load_tables([SCHREIBER]), cfg.resolve(cfg.models.dir), cfg, None)
    for joint in ("hip_flexion", "hip_abduction", "knee_flexion"):
        r = result[joint]
        assert r["n"] > 0 and r["unsafe"] == 0
        assert r["rel_rmse_mean"] < r["baseline_population_mean"]["rel_rmse_mean"]
        assert "leave_subjects_out" in r
        assert r["subjects_seen_in_training"] == 1.0 and r["note"]  # the very persons it was trained on


def test_zero_epochs_is_the_speed_prior_exactly(knee):
    _, X, y = knee
    est = KeypointRegressor(hidden=(8,), epochs=0).fit(X, y)
    prior = train_mod.prior_keypoints(est, X)
    np.testing.assert_allclose(est.predict(X), prior, atol=1e-12)
    net = est.export()
    assert net.prior_only
    first = net.predict(X[:1])
    first[0, 3, 1] += 1.0  # callers may change what they get without touching the kept copy
    for i in (0, 5, 0):
        np.testing.assert_allclose(net.predict(X[i:i + 1]), prior[i:i + 1], atol=1e-12)


def test_spline_of_predictions_is_periodic(knee):
    _, X, y = knee
    kp = KeypointRegressor(hidden=(8,), epochs=1).fit(X, y).predict(X[:3])
    for k in kp:
        s = KeypointSpline(k)
        assert float(s(0.0)) == pytest.approx(float(s(1.0)))


def test_history_partner_is_the_same_person_and_leg_at_the_nearest_speed_never_itself(tmp_path):
    raw = synthetic_table(n_subjects=3, cycles_per_subject=4)  # speeds 0.4, 0.6, 0.8, 1.0 per subject
    raw["leg"] = ["L", "R", "L", "R"] * 3
    raw = raw[~((raw["subject_id"] == "S02") & (raw["stride_index"] > 0))]  # S02: one cycle
    raw.to_parquet(tmp_path / "t.parquet")
    df = load_tables([tmp_path / "t.parquet"])
    c = cycles(df, "knee_flexion")
    partner = history_partners(c)
    assert partner.tolist() == [2, 3, 0, 1, 6, 7, 4, 5, -1]  # the other leg's nearer speed loses
    pop = lambda v: np.zeros(np.shape(v))  # noqa: E731 - offsets against a zero population: the means
    offsets = history_offsets(c, pop)
    assert np.isnan(offsets[-1]) and np.isfinite(offsets[:-1]).all()
    assert offsets[0] == pytest.approx(c.curves[2, :-1].mean())
    # the synthetic persons differ by an offset, not cycle to cycle: the partner's offset is close
    assert np.degrees(np.sqrt(history_noise(c, pop))) < 3.0
    # each cycle 10° off its partner
    raw["knee_flexion_deg"] = [v + 10.0 * (i // 2 % 2) for i, v in enumerate(raw["knee_flexion_deg"])]
    raw.to_parquet(tmp_path / "jumpy.parquet")
    jumpy = cycles(load_tables([tmp_path / "jumpy.parquet"]), "knee_flexion")
    assert np.degrees(np.sqrt(history_noise(jumpy, pop))) > 5.0


@pytest.mark.parametrize(("net_mean", "chosen_epochs"), [(0.0990, 0), (0.0970, 150)])
def test_search_keeps_the_speed_prior_unless_a_network_beats_it_clearly(monkeypatch, tmp_path, net_mean, chosen_epochs):
    """Out-of-fold gaps below PRIOR_MARGIN are noise: the cheaper prior-only model is kept, and the
    smallest anchor gain within it (here gain 1 is 0.05 points better than 0: not enough)."""
    means = {0: 0.1000, 20: 0.1200, 150: net_mean}

    def scored(c, params, seed, limits, bar):
        epochs = params.get("epochs", 150)
        return {g: {"errors": np.array([means.get(epochs, 0.2) - 0.0005 * g])} for g in train_mod.ANCHOR_GAINS}

    monkeypatch.setattr(train_mod, "cross_validate", scored)
    assert 0.1000 - 0.0970 > train_mod.PRIOR_MARGIN > 0.1000 - 0.0990
    c = cycles(load_tables([write_table(tmp_path / "t.parquet")]), "hip_flexion")
    params, gain, _, results = train_mod.search_joint(c, 0, {}, lambda *a, **k: None, _NoBar())
    assert params.get("epochs", 150) == chosen_epochs and gain == 0.0
    assert len(results) == len(train_mod.SEARCH["small"]) * len(train_mod.ANCHOR_GAINS)


class _NoBar:
    def update(self, n: int) -> None:
        pass


def test_a_late_prediction_is_a_timing_error_not_a_shape_error():
    """Issue 37: a curve predicted 3 % of the cycle late has the real shape: aligned error 0 at a
    shift of +3; a shift beyond the ±5 % window is not aligned away."""
    from services.trajectory.evaluate import aligned_errors

    phase = np.linspace(0.0, 1.0, 101)
    real = np.stack([30 * np.sin(2 * np.pi * phase), 10 + 20 * np.cos(4 * np.pi * phase)])
    late = np.stack([30 * np.sin(2 * np.pi * (phase - 0.03)), 10 + 20 * np.cos(4 * np.pi * (phase - 0.03))])
    errors, shifts = aligned_errors(late, real)
    assert shifts.tolist() == [3, 3] and np.allclose(errors, 0.0, atol=1e-9)
    far = np.stack([30 * np.sin(2 * np.pi * (phase + 0.08))])
    errors, shifts = aligned_errors(far, real[:1])
    assert shifts.tolist() == [-5] and errors[0] > 0.02
