"""Gait period prior: Gaussian process regression from pilot parameters and speed to the stride time.

Inputs are the five columns of `FEATURES` (sex coded F=0, M=1), standardised; speed enters as
log(speed) because the period grows like a power of 1/speed towards slow walking. The target is
log(period) by default (periods span 0.7–4 s and their spread grows with them; see docs/period.md for
the measurement that chose it). Outside the training range the predictive std is inflated with the
standardised distance outside, the output is clamped to [min_period_s, max_period_s] and flagged
`extrapolated`: the model never extrapolates silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import (
    RBF,
    ConstantKernel,
    DotProduct,
    ExpSineSquared,
    Kernel,
    Matern,
    RationalQuadratic,
    WhiteKernel,
)
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_array, check_is_fitted

from services.period.gp import (
    FEATURES,
    SPEED_COLUMN,
    Member,
    PeriodGP,
    PeriodPrediction,
    profile_features,
    rescaled,
    transform_raw,
)

__all__ = ["FEATURES", "KERNEL_NAMES", "PeriodPrediction", "PeriodRegressor", "export_gp", "feature_matrix",
           "make_kernel", "profile_features", "rescaled"]


KERNEL_NAMES = ("rbf", "matern05", "matern15", "matern25", "rational_quadratic", "dot_product", "exp_sine_squared")


def make_kernel(name: str, n_features: int = len(FEATURES), pilot_length_scale_min: float = 1e-2) -> Kernel:
    """ConstantKernel × <variable kernel> + WhiteKernel, as in the baseline's search.

    Stationary kernels get one length scale per feature (ARD). `pilot_length_scale_min` bounds the
    length scales of the pilot features (all but speed) from below, in standard deviations: with
    ~50 subjects, short length scales on age/height/mass only memorise individuals (measured in
    docs/period.md), so this bound is chosen by leave-subjects-out search.
    """
    bounds = np.array([(pilot_length_scale_min, 1e3)] * n_features)
    bounds[SPEED_COLUMN] = (1e-2, 1e3)
    start = np.clip(np.ones(n_features), bounds[:, 0] * 2, None)
    variable: Kernel
    if name == "rbf":
        variable = RBF(start, bounds)
    elif name.startswith("matern"):
        variable = Matern(start, bounds, nu={"matern05": 0.5, "matern15": 1.5, "matern25": 2.5}[name])
    elif name == "rational_quadratic":
        variable = RationalQuadratic(1.0, 1.0, (1e-2, 1e3), (1e-4, 1e2))
    elif name == "dot_product":
        variable = DotProduct(1.0, (1e-4, 1e2))
    elif name == "exp_sine_squared":
        variable = ExpSineSquared(1.0, 5.0, (1e-2, 1e3), (1e-2, 1e2))
    else:
        raise ValueError(f"unknown kernel {name!r}; choose one of {', '.join(KERNEL_NAMES)}")
    return ConstantKernel(1.0, (1e-3, 1e2)) * variable + WhiteKernel(1e-2, (1e-6, 1e0))


def feature_matrix(df: pd.DataFrame) -> np.ndarray:
    """(n, 5) float array of `FEATURES` from a stride table; NaN where a value is unknown."""
    sex = df["sex"].map({"F": 0.0, "M": 1.0}).astype(float)
    cols = [sex if c == "sex" else pd.to_numeric(df[c], errors="coerce").astype(float) for c in FEATURES]
    return np.column_stack([np.asarray(c, dtype=float) for c in cols])


@dataclass(frozen=True)
class _Member:
    """One GP of the model, fitted on one seeded subsample with its own scaling and speed trend."""

    scaler: StandardScaler
    trend: np.ndarray
    gp: GaussianProcessRegressor
    feature_min: np.ndarray
    feature_max: np.ndarray


class PeriodRegressor(RegressorMixin, BaseEstimator):
    """GPR gait period model with the scikit-learn estimator API (clone, GridSearchCV, GroupKFold).

    `max_train_rows` fits the GP on a seeded random subset of the complete rows (speed of fit and
    predict; see docs/period.md for its measured accuracy effect). `n_subsamples` > 1 fits that many
    GPs on different subsets (seeds random_state, +1, ...) and predicts their mixture: one subset is a
    draw whose luck moved the out-of-fold RMSE by ±0.01 s (measured), the mixture removes the draw.
    `std_scale` multiplies the predictive std: the GP's marginal likelihood sees within-subject
    repetitions and underestimates how far a *new* person lies from the mean, so training sets it
    from leave-subjects-out residuals (calibrated 95 % interval, see train.py).
    """

    def __init__(
        self,
        kernel: str | Kernel = "matern15",
        log_target: bool = True,
        speed_trend: bool = True,
        pilot_length_scale_min: float = 1e-2,
        min_period_s: float = 0.7,
        max_period_s: float = 5.0,
        extrapolation_std: float = 0.25,
        std_scale: float = 1.0,
        max_train_rows: int | None = None,
        n_subsamples: int = 1,
        n_restarts_optimizer: int = 0,
        random_state: int | None = 0,
    ) -> None:
        self.kernel = kernel
        self.log_target = log_target
        self.speed_trend = speed_trend
        self.pilot_length_scale_min = pilot_length_scale_min
        self.min_period_s = min_period_s
        self.max_period_s = max_period_s
        self.extrapolation_std = extrapolation_std
        self.std_scale = std_scale
        self.max_train_rows = max_train_rows
        self.n_subsamples = n_subsamples
        self.n_restarts_optimizer = n_restarts_optimizer
        self.random_state = random_state

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, X, y) -> PeriodRegressor:
        """Rows with any non-finite input or a non-positive/non-finite period are dropped and
        counted in `n_dropped_` (the data has unknown height/mass for some subjects)."""
        X = check_array(X, dtype=float, ensure_all_finite=False)
        y = np.asarray(y, dtype=float).ravel()
        if X.shape[1] != len(FEATURES):
            raise ValueError(f"X has {X.shape[1]} columns, expected {len(FEATURES)}: {', '.join(FEATURES)}")
        if len(y) != len(X):
            raise ValueError(f"X has {len(X)} rows but y has {len(y)}")
        if not self.min_period_s < self.max_period_s:
            raise ValueError("min_period_s must be < max_period_s")
        keep = np.isfinite(X).all(axis=1) & np.isfinite(y) & (y > 0)
        self.n_dropped_ = int((~keep).sum())
        if keep.sum() < 2:
            raise ValueError(f"need at least 2 complete rows to fit, got {int(keep.sum())}")
        X, y = X[keep], y[keep]
        if self.n_subsamples < 1:
            raise ValueError("n_subsamples must be >= 1")
        seeds = [None if self.random_state is None else self.random_state + k for k in range(self.n_subsamples)]
        self.members_ = [self._fit_member(X, y, seed) for seed in seeds]
        self.kernel_ = self.members_[0].gp.kernel_  # reported; the members share the kernel's form
        self.feature_min_ = np.min([m.feature_min for m in self.members_], axis=0)
        self.feature_max_ = np.max([m.feature_max for m in self.members_], axis=0)
        self.n_train_ = sum(len(m.gp.y_train_) for m in self.members_)
        self.n_features_in_ = len(FEATURES)
        self.gp_ = export_gp(self)  # every prediction runs on the numpy twin, as in the service
        return self

    def _fit_member(self, X: np.ndarray, y: np.ndarray, seed: int | None) -> _Member:
        if self.max_train_rows is not None and len(y) > self.max_train_rows:
            # a seeded subsample: GP cost is cubic, and (measured) fewer within-subject repeats overfit less
            pick = np.sort(np.random.default_rng(seed).choice(len(y), self.max_train_rows, replace=False))
            X, y = X[pick], y[pick]
        Z = transform_raw(X)
        scaler = StandardScaler().fit(Z)
        scaler.scale_[scaler.scale_ == 0] = 1.0
        kernel = self.kernel
        if isinstance(kernel, str):
            kernel = make_kernel(kernel, len(FEATURES), self.pilot_length_scale_min)
        gp = GaussianProcessRegressor(
            kernel=kernel, normalize_y=True, alpha=1e-6, n_restarts_optimizer=self.n_restarts_optimizer,
            random_state=seed,
        )
        Zs = scaler.transform(Z)
        target = np.log(y) if self.log_target else y
        trend = self._fit_trend(Zs[:, SPEED_COLUMN], target)
        gp.fit(Zs, target - np.polyval(trend, Zs[:, SPEED_COLUMN]))
        return _Member(scaler, trend, gp, X.min(axis=0), X.max(axis=0))

    def _fit_trend(self, log_speed: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Least-squares line of the target on (standardised) log-speed: the GP's mean function, so
        that far from the data the prior follows the cadence power law instead of reverting to the
        average period (a 1.3 s stride at 0.1 m/s would be implausible)."""
        if not self.speed_trend or np.ptp(log_speed) == 0:
            return np.zeros(2)
        return np.polyfit(log_speed, target, 1)

    # -- prediction ----------------------------------------------------------------------------
    def predict_period(self, X) -> PeriodPrediction:
        """Median period, std, 95 % interval and the extrapolation flag, clamped to the period range
        (computed by the exported numpy twin, `gp.PeriodGP`)."""
        check_is_fitted(self, "gp_")
        X = check_array(X, dtype=float, ensure_all_finite=False)
        return self.gp_.predict_period(X)

    def predict(self, X, return_std: bool = False):
        check_is_fitted(self, "gp_")
        return self.gp_.predict(check_array(X, dtype=float, ensure_all_finite=False), return_std)

    def predict_one(self, age_years: float, sex: str, height_m: float, mass_kg: float, speed_m_s: float):
        """(period_s, std_s, log_std, extrapolated) for one pilot at one speed (`PeriodGP.predict_one`)."""
        check_is_fitted(self, "gp_")
        return self.gp_.predict_one(age_years, sex, height_m, mass_kg, speed_m_s)


def _kernel_dict(kernel: Kernel) -> dict:
    """The fitted `ConstantKernel × variable + WhiteKernel` as numbers (gp.kernel_cross)."""
    try:
        product, white = kernel.k1, kernel.k2
        constant, variable = product.k1, product.k2
        assert isinstance(white, WhiteKernel) and isinstance(constant, ConstantKernel)
    except (AttributeError, AssertionError):
        raise ValueError(f"kernel {kernel} is not ConstantKernel × k + WhiteKernel: no numpy form") from None
    k = {"constant": float(constant.constant_value), "noise_level": float(white.noise_level)}
    if isinstance(variable, Matern) and variable.nu in (0.5, 1.5, 2.5):
        form = {0.5: "matern05", 1.5: "matern15", 2.5: "matern25"}[variable.nu]
        return {**k, "form": form, "length_scale": np.atleast_1d(variable.length_scale).astype(float)}
    if isinstance(variable, RBF) and not isinstance(variable, Matern):
        return {**k, "form": "rbf", "length_scale": np.atleast_1d(variable.length_scale).astype(float)}
    if isinstance(variable, RationalQuadratic):
        return {**k, "form": "rational_quadratic", "length_scale": float(variable.length_scale),
                "alpha": float(variable.alpha)}
    if isinstance(variable, DotProduct):
        return {**k, "form": "dot_product", "sigma_0": float(variable.sigma_0)}
    raise ValueError(f"kernel {variable} has no numpy form (supported: rbf, matern ν 0.5/1.5/2.5, "
                     "rational_quadratic, dot_product)")


def export_gp(model: PeriodRegressor) -> PeriodGP:
    """The fitted members as numpy arrays: what the artifact stores and every prediction uses."""
    members = []
    for m in model.members_:
        gp = m.gp
        members.append(Member(
            mean=m.scaler.mean_.copy(), scale=m.scaler.scale_.copy(), trend=np.asarray(m.trend, dtype=float),
            kernel=_kernel_dict(gp.kernel_), X_train=np.asarray(gp.X_train_, dtype=float),
            alpha=np.asarray(gp.alpha_, dtype=float).ravel(),
            L_inv=np.linalg.inv(gp.L_),  # once here, so a prediction is a product, not a solve
            y_mean=float(np.ravel(gp._y_train_mean)[0]), y_std=float(np.ravel(gp._y_train_std)[0]),
            feature_min=m.feature_min.copy(), feature_max=m.feature_max.copy(),
        ))
    return PeriodGP(tuple(members), model.log_target, model.min_period_s, model.max_period_s,
                    model.extrapolation_std, model.std_scale)
