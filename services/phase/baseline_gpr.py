"""The thesis baseline: Gaussian process regression from joint positions and velocities to the phase.

As in the thesis (section 4.2.4 / 5.1): inputs are the angles and their derivatives with respect to
the normalised time of the cycle (here: velocity × period, deg per cycle), standardised; the
output is the phase in % of the cycle as a plain (not circular) regression target; kernel
`C × RationalQuadratic` (the thesis' best) plus a `WhiteKernel`. Exact GPR is O(n³), so fitting
uses a random subset of `max_samples` points (the thesis had to compress its data for the same
reason). Kept as a comparison point: its error at the 0/100 % boundary is what the circular model
removes.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, RationalQuadratic, WhiteKernel
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted, check_X_y, validate_data


class BaselinePhaseGPR(RegressorMixin, BaseEstimator):
    """`fit(X, phase in [0, 1))`, `predict(X) -> phase in [0, 1)` (clipped, not wrapped)."""

    def __init__(self, max_samples: int = 800, n_restarts_optimizer: int = 0, random_state: int = 0) -> None:
        self.max_samples = max_samples
        self.n_restarts_optimizer = n_restarts_optimizer
        self.random_state = random_state

    def fit(self, X: np.ndarray, y: np.ndarray) -> BaselinePhaseGPR:
        X, y = check_X_y(X, y, dtype=np.float64)
        rng = np.random.default_rng(self.random_state)
        keep = rng.choice(len(X), size=min(self.max_samples, len(X)), replace=False)
        self.scaler_ = StandardScaler().fit(X[keep])
        kernel = (ConstantKernel(1.0, (1e-4, 1e4)) * RationalQuadratic(1.0, 1.0, (1e-3, 1e2), (1e-4, 1e2))
                  + WhiteKernel(1.0, (1e-6, 1e3)))
        self.gpr_ = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=self.n_restarts_optimizer,
                                             random_state=self.random_state)
        self.gpr_.fit(self.scaler_.transform(X[keep]), 100.0 * y[keep])
        self.n_features_in_ = X.shape[1]
        return self

    def __getstate__(self) -> dict:
        """Pickle the training subset and the fitted kernel only (KBs instead of the 800×800 Cholesky
        factor); `__setstate__` refactors it without re-optimising, so predictions are identical."""
        state = dict(self.__dict__)
        gpr = state.pop("gpr_", None)
        if gpr is not None:
            state["_fitted"] = (gpr.kernel_, gpr.X_train_, gpr._y_train_mean + gpr._y_train_std * gpr.y_train_)
        return state

    def __setstate__(self, state: dict) -> None:
        fitted = state.pop("_fitted", None)
        self.__dict__.update(state)
        if fitted is not None:
            kernel, X, y = fitted
            self.gpr_ = GaussianProcessRegressor(kernel, normalize_y=True, optimizer=None).fit(X, y)

    def predict(self, X: np.ndarray, return_std: bool = False):
        check_is_fitted(self, "gpr_")
        X = validate_data(self, X, reset=False, dtype=np.float64)
        mean, std = self.gpr_.predict(self.scaler_.transform(X), return_std=True)
        phase = np.clip(mean / 100.0, 0.0, np.nextafter(1.0, 0.0))
        return (phase, std / 100.0) if return_std else phase
