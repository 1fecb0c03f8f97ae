"""The period prior at run time: the fitted Gaussian processes as numpy arrays, and the artifact.

`PeriodRegressor` (model.py, scikit-learn) fits; at the end of `fit` it exports its members into a
`PeriodGP`, and every prediction, in training, evaluation and the service, goes through this numpy
twin. So the service never imports scikit-learn, scipy or pandas: it starts in a fraction of a second,
also when it is restarted on a loaded machine (docs/period.md).

Per member the GP mean is K(x, X) α and its variance k(x, x) − |L⁻¹ K(X, x)|² (L the Cholesky factor
of the training covariance, inverted once at export), as `GaussianProcessRegressor.predict` computes
them; `tests/test_period_model.py` checks both against scikit-learn for every kernel of the search.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.artifact import ModelLoadError, load_artifact

FEATURES = ("age_years", "sex", "height_m", "mass_kg", "speed_m_s")
SPEED_COLUMN = FEATURES.index("speed_m_s")
MIN_SPEED_FOR_LOG = 0.05  # m/s; speeds below (standing) are far outside the data and flagged anyway
Z95 = 1.959964

ARTIFACT_KIND = "period"
ARTIFACT_VERSION = 2  # 2: the GPs as numpy arrays (`PeriodGP.to_dict`); 1 pickled the scikit-learn model
KERNEL_FORMS = ("rbf", "matern05", "matern15", "matern25", "rational_quadratic", "dot_product")


@dataclass(frozen=True)
class PeriodPrediction:
    period_s: np.ndarray
    std_s: np.ndarray  # ≈ period · log_std (delta method) for a log-target model
    lower_s: np.ndarray  # 95 % interval, clamped to the physical range
    upper_s: np.ndarray
    log_std: np.ndarray  # predictive std of log(period) (what the online filter uses as its prior)
    extrapolated: np.ndarray  # bool per row: outside the training range and/or clamped

    def subset(self, mask: np.ndarray) -> PeriodPrediction:
        """The rows of `mask` (bool or indices)."""
        return PeriodPrediction(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))


def profile_features(age_years: float, sex: str, height_m: float, mass_kg: float, speed_m_s: float) -> np.ndarray:
    if sex not in ("F", "M"):
        raise ValueError(f"sex must be 'F' or 'M', got {sex!r}")
    return np.array([[age_years, 0.0 if sex == "F" else 1.0, height_m, mass_kg, speed_m_s]], dtype=float)


def rescaled(pred: PeriodPrediction, factor: float, min_s: float, max_s: float) -> PeriodPrediction:
    """The same prediction with its log-std multiplied by `factor` (calibration)."""
    log_std = pred.log_std * factor
    lower = np.clip(pred.period_s * np.exp(-Z95 * log_std), min_s, max_s)
    upper = np.clip(pred.period_s * np.exp(Z95 * log_std), min_s, max_s)
    return PeriodPrediction(pred.period_s, pred.period_s * log_std, lower, upper, log_std, pred.extrapolated)


def transform_raw(X: np.ndarray) -> np.ndarray:
    """Speed → log(speed); the other features as they are."""
    Z = np.array(X, dtype=float, copy=True)
    Z[:, SPEED_COLUMN] = np.log(np.maximum(Z[:, SPEED_COLUMN], MIN_SPEED_FOR_LOG))
    return Z


def _sq_dists(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Squared distances from the differences (|a|² + |b|² − 2ab cancels near training points)."""
    diff = A[:, None, :] - B[None, :, :]
    return np.einsum("ijk,ijk->ij", diff, diff)


def kernel_cross(k: dict[str, Any], A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """K(A, B) of `constant · variable` (the WhiteKernel adds nothing between distinct points)."""
    form = k["form"]
    if form == "dot_product":
        base = A @ B.T + k["sigma_0"] ** 2
    elif form == "rational_quadratic":
        base = (1.0 + _sq_dists(A, B) / (2.0 * k["alpha"] * k["length_scale"] ** 2)) ** -k["alpha"]
    else:
        ls = np.asarray(k["length_scale"], dtype=float)
        d2 = _sq_dists(A / ls, B / ls)
        if form == "rbf":
            base = np.exp(-0.5 * d2)
        else:
            d = np.sqrt(d2) * {"matern05": 1.0, "matern15": math.sqrt(3.0), "matern25": math.sqrt(5.0)}[form]
            poly = {"matern05": 1.0, "matern15": 1.0 + d, "matern25": 1.0 + d + d * d / 3.0}[form]
            base = poly * np.exp(-d)
    return k["constant"] * base


def kernel_diag(k: dict[str, Any], A: np.ndarray) -> np.ndarray:
    """k(a, a) of the whole kernel, the WhiteKernel's noise included (the prediction of a new stride)."""
    base = (A * A).sum(1) + k["sigma_0"] ** 2 if k["form"] == "dot_product" else np.ones(len(A))
    return k["constant"] * base + k["noise_level"]


@dataclass(frozen=True)
class Member:
    """One GP of the mixture: its scaling, speed trend, training inputs and factors."""

    mean: np.ndarray  # standardisation of the transformed features
    scale: np.ndarray
    trend: np.ndarray  # line of the target on standardised log-speed (the GP's mean function)
    kernel: dict[str, Any]
    X_train: np.ndarray  # standardised
    alpha: np.ndarray  # K⁻¹ (y − ȳ) / σ_y
    L_inv: np.ndarray  # inverse of the lower Cholesky factor of K
    y_mean: float  # normalize_y of the GP
    y_std: float
    feature_min: np.ndarray  # training box of the raw features
    feature_max: np.ndarray

    def predict(self, Zx: np.ndarray, extrapolation_std: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mean and std in the target space (std inflated outside the training box) and the distance
        outside it, from inputs after `transform_raw`."""
        Z = (Zx - self.mean) / self.scale
        K = kernel_cross(self.kernel, Z, self.X_train)
        mu = self.y_std * (K @ self.alpha) + self.y_mean + np.polyval(self.trend, Z[:, SPEED_COLUMN])
        V = self.L_inv @ K.T
        var = np.maximum(kernel_diag(self.kernel, Z) - np.einsum("ij,ij->j", V, V), 0.0) * self.y_std**2
        outside = self.outside_distance(Zx)
        return mu, np.sqrt(var + (extrapolation_std * outside) ** 2), outside

    def outside_distance(self, Zx: np.ndarray) -> np.ndarray:
        """Euclidean distance outside the training box, in standardised (transformed) units."""
        zmin = transform_raw(self.feature_min[None])[0]
        zmax = transform_raw(self.feature_max[None])[0]
        excess = np.maximum(Zx - zmax, 0) + np.maximum(zmin - Zx, 0)
        return np.sqrt(((excess / self.scale) ** 2).sum(axis=1))


@dataclass(frozen=True)
class PeriodGP:
    """The mixture of GPs: mean of the members' means, within- plus between-member variance; the
    output clamped to [min_period_s, max_period_s] and flagged outside the training range."""

    members: tuple[Member, ...]
    log_target: bool
    min_period_s: float
    max_period_s: float
    extrapolation_std: float
    std_scale: float

    @property
    def feature_min_(self) -> np.ndarray:
        return np.min([m.feature_min for m in self.members], axis=0)

    @property
    def feature_max_(self) -> np.ndarray:
        return np.max([m.feature_max for m in self.members], axis=0)

    def predict_period(self, X) -> PeriodPrediction:
        """Median period, std, 95 % interval and the extrapolation flag, clamped to the period range."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != len(FEATURES):
            raise ValueError(f"X has {X.shape[-1]} columns, expected {len(FEATURES)}: {', '.join(FEATURES)}")
        bad = ~np.isfinite(X)
        if bad.any():
            names = sorted({FEATURES[j] for j in np.nonzero(bad)[1]})
            raise ValueError(f"non-finite input in {', '.join(names)}: the period model needs every feature")
        Zx = transform_raw(X)
        mus, sds, outside = [], [], np.zeros(len(X))
        for m in self.members:
            mu, sd, out = m.predict(Zx, self.extrapolation_std)
            mus.append(mu)
            sds.append(sd)
            outside = np.maximum(outside, out)
        mu = np.mean(mus, axis=0)
        sd = self.std_scale * np.sqrt(np.mean(np.square(sds), axis=0) + np.var(mus, axis=0))
        if self.log_target:
            period, lower, upper = np.exp(mu), np.exp(mu - Z95 * sd), np.exp(mu + Z95 * sd)
            log_sd = sd
        else:
            period, lower, upper = mu, mu - Z95 * sd, mu + Z95 * sd
            log_sd = sd / np.maximum(np.abs(mu), self.min_period_s)
        clamped = (period < self.min_period_s) | (period > self.max_period_s)
        lo, hi = self.min_period_s, self.max_period_s
        period, lower, upper = np.clip(period, lo, hi), np.clip(lower, lo, hi), np.clip(upper, lo, hi)
        return PeriodPrediction(period, period * log_sd, lower, upper, log_sd, (outside > 0) | clamped)

    def predict(self, X, return_std: bool = False):
        pred = self.predict_period(X)
        return (pred.period_s, pred.std_s) if return_std else pred.period_s

    def predict_one(self, age_years: float, sex: str, height_m: float, mass_kg: float, speed_m_s: float):
        """(period_s, std_s, log_std, extrapolated) for one pilot at one speed."""
        pred = self.predict_period(profile_features(age_years, sex, height_m, mass_kg, speed_m_s))
        return float(pred.period_s[0]), float(pred.std_s[0]), float(pred.log_std[0]), bool(pred.extrapolated[0])

    # -- artifact payload --------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain numbers and numpy arrays only: loading it needs nothing but numpy."""
        settings = {k: getattr(self, k) for k in ("log_target", "min_period_s", "max_period_s",
                                                   "extrapolation_std", "std_scale")}
        return {**settings, "members": [dict(m.__dict__) for m in self.members]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PeriodGP:
        members = tuple(Member(**m) for m in d["members"])
        if not members:
            raise ValueError("no members")
        return cls(members, bool(d["log_target"]), float(d["min_period_s"]), float(d["max_period_s"]),
                   float(d["extrapolation_std"]), float(d["std_scale"]))


def load_period_model(path: Path):
    """(PeriodGP, AdaptSettings, artifact header); raises shared.artifact.ModelLoadError."""
    from services.period.adapt import AdaptSettings

    payload, header = load_artifact(path, ARTIFACT_KIND, ARTIFACT_VERSION)
    try:
        gp = PeriodGP.from_dict(payload["gp"])
        settings = AdaptSettings(**(payload.get("adapt") or {}))
        forms = {m.kernel["form"] for m in gp.members}
        if not forms <= set(KERNEL_FORMS):
            raise ValueError(f"unknown kernel form {sorted(forms - set(KERNEL_FORMS))}")
        probe = gp.predict_one(30.0, "F", 1.70, 62.0, 1.0)  # shapes and values, before anyone relies on it
        if not all(np.isfinite(probe[:3])):
            raise ValueError(f"non-finite prediction {probe}")
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise ModelLoadError(f"{path}: the period artifact holds no usable fitted model ({exc!r}) — retrain "
                             "with `exo train period`") from exc
    return gp, settings, header
