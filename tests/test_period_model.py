"""The period GPR estimator: scikit-learn API, extrapolation safety, NaN handling, artifact errors."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError
from sklearn.model_selection import GridSearchCV, GroupKFold

from services.period.adapt import AdaptSettings
from services.period.gp import ARTIFACT_KIND, ARTIFACT_VERSION, load_period_model
from services.period.model import PeriodRegressor, feature_matrix, make_kernel, profile_features
from shared.artifact import ModelLoadError, save_artifact


def synthetic_pilots(n_subjects: int = 8, per_subject: int = 5, seed: int = 0):
    """Rows (age, sex, height, mass, speed) -> period with a cadence law and a per-subject offset."""
    rng = np.random.default_rng(seed)
    X, y, groups = [], [], []
    for s in range(n_subjects):
        age, sex, height = rng.uniform(20, 60), float(s % 2), rng.uniform(1.6, 1.9)
        mass, offset = 25 * height**2 + rng.normal(0, 5), rng.normal(0, 0.03)
        for speed in np.linspace(0.5, 1.5, per_subject):
            X.append([age, sex, height, mass, speed])
            y.append(1.05 * speed**-0.45 * (height / 1.75) ** 0.3 * np.exp(offset + rng.normal(0, 0.01)))
            groups.append(s)
    return np.array(X), np.array(y), np.array(groups)


@pytest.fixture(scope="module")
def fitted() -> PeriodRegressor:
    X, y, _ = synthetic_pilots()
    return PeriodRegressor(kernel="matern15", pilot_length_scale_min=30.0).fit(X, y)


def test_estimator_api_clone_and_grid_search_with_groups():
    X, y, groups = synthetic_pilots()
    model = PeriodRegressor(kernel="rbf", log_target=False)
    assert clone(model).get_params() == model.get_params()
    search = GridSearchCV(PeriodRegressor(), {"kernel": ["matern15", "dot_product"]}, cv=GroupKFold(n_splits=4),
                          scoring="neg_root_mean_squared_error")
    search.fit(X, y, groups=groups)
    assert search.best_params_["kernel"] in ("matern15", "dot_product")
    assert -search.best_score_ < 0.1  # seconds: the synthetic law is learnable across subjects
    with pytest.raises(NotFittedError):
        PeriodRegressor().predict(X)


def test_inside_range_accurate_and_not_flagged(fitted):
    X, y, _ = synthetic_pilots(n_subjects=3, seed=7)
    pred = fitted.predict_period(np.clip(X, fitted.feature_min_, fitted.feature_max_))
    assert not pred.extrapolated.any()
    assert np.all((pred.lower_s < pred.period_s) & (pred.period_s < pred.upper_s))
    assert np.mean(np.abs(pred.period_s - y) / y) < 0.06


def test_extrapolation_grows_std_clamps_and_flags(fitted):
    inside = fitted.predict_period(profile_features(40, "M", 1.75, 75, 1.0))
    slow = fitted.predict_period(np.vstack([profile_features(40, "M", 1.75, 75, v) for v in (0.3, 0.1, 0.0)]))
    assert not inside.extrapolated[0] and slow.extrapolated.all()
    assert np.all(np.diff(np.r_[inside.log_std, slow.log_std]) > 0), "std must grow away from the data"
    assert np.all(slow.period_s <= fitted.max_period_s) and np.all(slow.upper_s <= fitted.max_period_s)
    tall_old = fitted.predict_period(profile_features(95, "F", 2.2, 180, 1.0))
    assert tall_old.extrapolated[0] and tall_old.log_std[0] > inside.log_std[0]
    fast = fitted.predict_period(profile_features(40, "M", 1.75, 75, 3.0))
    assert fast.extrapolated[0] and fast.period_s[0] >= fitted.min_period_s


def test_nan_rows_dropped_with_count_and_nan_inputs_rejected():
    X, y, _ = synthetic_pilots()
    X[:4, 2] = np.nan  # unknown height
    y[5] = np.nan
    model = PeriodRegressor(kernel="dot_product").fit(X, y)
    assert model.n_dropped_ == 5 and model.n_train_ == len(y) - 5
    with pytest.raises(ValueError, match="height_m"):
        model.predict(X[:1])
    with pytest.raises(ValueError, match="columns"):
        model.predict(X[:, :4])


def test_artifact_round_trip_and_load_errors(tmp_path, fitted):
    path = tmp_path / "period.joblib"
    with pytest.raises(ModelLoadError, match="missing"):
        load_period_model(path)
    save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION, {"gp": fitted.gp_.to_dict(), "adapt": {"obs_std_log": 0.04}},
                  {})
    model, settings, _ = load_period_model(path)
    assert settings.obs_std_log == 0.04
    np.testing.assert_allclose(model.predict(profile_features(40, "F", 1.7, 60, 1.0)),
                               fitted.predict(profile_features(40, "F", 1.7, 60, 1.0)))
    raw = path.read_bytes()
    path.write_bytes(raw[:-20])
    with pytest.raises(ModelLoadError, match="checksum"):
        load_period_model(path)
    save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION + 1, {"gp": fitted.gp_.to_dict()}, {})
    with pytest.raises(ModelLoadError, match="version"):
        load_period_model(path)
    save_artifact(path, "phase", ARTIFACT_VERSION, {"gp": fitted.gp_.to_dict()}, {})
    with pytest.raises(ModelLoadError, match="expected 'period'"):
        load_period_model(path)
    save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION, {"model": PeriodRegressor()}, {})
    with pytest.raises(ModelLoadError, match="no usable fitted"):
        load_period_model(path)
    save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION, {"gp": {"members": []}}, {})
    with pytest.raises(ModelLoadError, match="no usable fitted"):
        load_period_model(path)
    good = fitted.gp_.to_dict()
    for corrupt in ({"form": "exp_sine_squared"}, {"alpha": np.full(3, np.nan)}, {"L_inv": None}):
        member = {**good["members"][0], **{k: v for k, v in corrupt.items() if k != "form"}}
        if "form" in corrupt:
            member["kernel"] = {**member["kernel"], "form": corrupt["form"]}
        save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION, {"gp": {**good, "members": [member]}}, {})
        with pytest.raises(ModelLoadError, match="no usable fitted"):
            load_period_model(path)
    save_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION, {"gp": good, "adapt": {"bogus": 1}}, {})
    with pytest.raises(ModelLoadError, match="no usable fitted"):
        load_period_model(path)


def test_shipped_model_is_plausible_and_flags_standing():
    from shared.config import load_config

    cfg = load_config(environ={})
    model, settings, header = load_period_model(cfg.model_path("period"))
    assert header["meta"]["cv_metrics"]["n"] > 1000 and 0.01 < settings.obs_std_log < 0.1
    typical = model.predict_period(profile_features(30, "F", 1.70, 62, 1.0))
    assert 0.9 < typical.period_s[0] < 1.4 and not typical.extrapolated[0]
    standing = model.predict_period(profile_features(30, "F", 1.70, 62, 0.0))
    assert standing.extrapolated[0] and standing.period_s[0] == cfg.period.max_s


def test_subsample_mixture_averages_members_and_widens_by_their_disagreement():
    X, y, _ = synthetic_pilots(n_subjects=10)
    kw = {"kernel": "matern15", "pilot_length_scale_min": 30.0, "max_train_rows": 20}
    mixture = PeriodRegressor(**kw, n_subsamples=3).fit(X, y)
    members = [PeriodRegressor(**kw, random_state=seed).fit(X, y) for seed in (0, 1, 2)]
    assert clone(mixture).get_params()["n_subsamples"] == 3 and len(mixture.members_) == 3
    probe = np.vstack([profile_features(40, "F", 1.70, 65, v) for v in (0.6, 1.0, 1.4)])
    pred = mixture.predict_period(probe)
    single = [m.predict_period(probe) for m in members]
    log_members = np.log([p.period_s for p in single])
    assert np.allclose(np.log(pred.period_s), log_members.mean(axis=0))  # member 0 is the seed-0 model
    within = np.sqrt(np.mean([p.log_std**2 for p in single], axis=0))
    assert np.all(pred.log_std >= within - 1e-12)
    with pytest.raises(ValueError):
        PeriodRegressor(n_subsamples=0).fit(X, y)


@pytest.mark.parametrize("kernel", ["rbf", "matern05", "matern15", "matern25", "rational_quadratic", "dot_product"])
def test_numpy_twin_predicts_what_scikit_learn_predicts(kernel):
    """Every prediction runs on the exported numpy GP (the service has no scikit-learn): mean and std
    of each member equal `GaussianProcessRegressor.predict`'s, for every kernel of the search."""
    from services.period.gp import transform_raw

    X, y, _ = synthetic_pilots(seed=3)
    model = PeriodRegressor(kernel=kernel, n_subsamples=2, max_train_rows=30).fit(X, y)
    probe = np.vstack([profile_features(a, s, h, m, v) for a, s, h, m, v in
                       [(25, "F", 1.62, 55, 0.4), (45, "M", 1.85, 90, 1.2), (70, "F", 1.7, 70, 2.4)]])
    Zx = transform_raw(probe)
    for member, twin in zip(model.members_, model.gp_.members, strict=True):
        Z = member.scaler.transform(Zx)
        mu, sd = member.gp.predict(Z, return_std=True)
        twin_mu, twin_sd, _ = twin.predict(Zx, extrapolation_std=0.0)
        np.testing.assert_allclose(twin_mu, mu + np.polyval(member.trend, Z[:, 4]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(twin_sd, sd, rtol=1e-7, atol=1e-10)


def test_kernel_without_numpy_form_is_refused_at_fit():
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel

    X, y, _ = synthetic_pilots()
    with pytest.raises(ValueError, match="no numpy form"):  # no ConstantKernel factor
        PeriodRegressor(kernel=RBF(1.0) + WhiteKernel(0.01)).fit(X, y)
    assert make_kernel("rbf").k2.__class__ is WhiteKernel  # the search's own kernels all have one


def test_train_period_cli_writes_an_artifact_the_service_loads(tmp_path):
    """`exo train period` end to end on a small synthetic table: search, report, format-2 artifact that
    loads with numpy alone and predicts what the report's final model predicted."""
    from conftest import run_exo

    data = tmp_path / "synthetic.parquet"
    assert run_exo("data", "synth", "-o", str(data), "--subjects", "10", "--cycles", "3").returncode == 0
    done = run_exo("train", "period", "--data", str(data), "--out", str(tmp_path / "models"),
                   "--report", str(tmp_path / "report"), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    gp, settings, header = load_period_model(tmp_path / "models" / "period.joblib")
    assert header["version"] == ARTIFACT_VERSION and header["meta"]["cycles"] > 0
    period_s, std_s, _log_std, _extrapolated = gp.predict_one(30, "F", 1.70, 62, 1.0)
    assert 0.7 <= period_s <= 5.0 and std_s > 0 and 0 < settings.obs_std_log < 0.5
    assert list((tmp_path / "report" / "period").glob("*.png")), "the report has its plots"


def test_two_labs_give_per_dataset_and_cross_lab_figures():
    """Period-only rows of a second lab join training; each lab is scored by a model fitted on the other
    (`cross_lab`), and the out-of-fold metrics split by dataset (`by_dataset`)."""
    from services.period.evaluate import by_dataset, usable_rows
    from services.period.train import cross_lab, training_rows
    from shared.gaitdata import labs, load_tables, write_table
    from shared.gaitdata.synth import synthesize

    df = synthesize(n_subjects=6, speeds=(0.6, 1.0, 1.4), cycles_per_speed=2)
    second = df["subject_id"].isin(sorted(df["subject_id"].unique())[3:])
    df.loc[second, "dataset"] = "lencioni2019_djsmeta"
    for col in ("hip_flexion_deg", "hip_abduction_deg", "knee_flexion_deg"):  # period-only, as the real table
        df.loc[second, col] = pd.Series([np.full(101, np.nan)] * int(second.sum()), index=df.index[second])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "two_labs.parquet"
        write_table(df, path)
        rows, _ = usable_rows(load_tables([path]))
    assert sorted(set(labs(rows))) == ["lencioni2019_djsmeta", "synthetic"]
    settings = AdaptSettings()
    model = PeriodRegressor(kernel="matern15", pilot_length_scale_min=30.0, max_train_rows=40)
    out = cross_lab(model, training_rows(rows), rows, settings)
    assert set(out) == {"lencioni2019_djsmeta", "synthetic"}
    assert out["synthetic"]["trained_on"] == ["lencioni2019_djsmeta"]
    assert out["synthetic"]["n"] == int((labs(rows) == "synthetic").sum())
    assert all(0 < m["mape"] < 0.5 for m in out.values())
    pred = clone(model).fit(feature_matrix(rows), rows["stride_time_s"].to_numpy(dtype=float)).predict_period(
        feature_matrix(rows))
    split = by_dataset(rows, pred, settings)
    assert set(split) == {"lencioni2019_djsmeta", "synthetic"} and sum(m["n"] for m in split.values()) == len(rows)
    assert by_dataset(rows[labs(rows) == "synthetic"], pred.subset(labs(rows) == "synthetic"), settings) == {}
