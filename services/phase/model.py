"""The learnable part of the phase estimator: joint state → phase on the circle.

`PhaseRegressor` is a scikit-learn style estimator: a small MLP (tanh) trained with torch to output
(cos 2πφ, sin 2πφ), so 0 % and 100 % are the same point and there is no boundary error. Inference
is numpy on the exported weights (the scaler folded into the first layer), in `net.py`: no torch and
no scikit-learn on the control path. Features of one leg, for the joints of a joint set
(`net.features`): angles (deg), velocities × period (deg per cycle), the log of the period (slow
walking has another knee pattern), and exponential moving averages of the angles with time
constants `EMA_TAUS` × period: a cheap, speed-invariant history that tells loading response from
pre-swing (both: knee flexing from ~5°) with the knee alone. One sub-model per joint set;
`PhaseModelSet.covering` gives every set the leg can feed (the estimator sums their (cos, sin)
outputs: the knee-only net saw far more cycles than the hip+knee one).
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted, check_X_y, validate_data

from services.phase.net import EMA_TAUS, KIND, VERSION, checked_phase_offset, circular_error, stored_version
from shared.artifact import load_artifact, save_artifact
from shared.keys import JointName

__all__ = ["PhaseRegressor", "save_model_set"]


class PhaseRegressor(RegressorMixin, BaseEstimator):
    """MLP on the circle: `fit(X, phase)`, `predict(X) -> phase in [0, 1)`.

    `score` is the negative circular RMSE (cycles), so model selection maximises it.
    """

    def __init__(self, hidden: Sequence[int] = (32, 32), epochs: int = 30, lr: float = 3e-3,
                 batch_size: int = 512, weight_decay: float = 1e-5, random_state: int = 0,
                 verbose: bool = False) -> None:
        self.hidden = hidden
        self.epochs = epochs
        self.lr = lr
        self.batch_size = batch_size
        self.weight_decay = weight_decay
        self.random_state = random_state
        self.verbose = verbose

    def fit(self, X: np.ndarray, y: np.ndarray) -> PhaseRegressor:
        import torch

        X, y = check_X_y(X, y, dtype=np.float64)
        if np.any((y < 0) | (y >= 1)):
            raise ValueError("phase targets must lie in [0, 1)")
        torch.manual_seed(self.random_state)
        rng = np.random.default_rng(self.random_state)
        mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-9
        xt = torch.tensor((X - mean) / scale, dtype=torch.float32)
        yt = torch.tensor(np.column_stack([np.cos(2 * np.pi * y), np.sin(2 * np.pi * y)]), dtype=torch.float32)
        sizes = [X.shape[1], *self.hidden, 2]
        layers: list[torch.nn.Module] = []
        for i in range(len(sizes) - 1):
            layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(torch.nn.Tanh())
        net = torch.nn.Sequential(*layers)
        opt = torch.optim.AdamW(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        steps = self.epochs * max(1, int(np.ceil(len(X) / self.batch_size)))
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=self.lr, total_steps=steps)
        self.loss_curve_ = []
        for _ in range(self.epochs):
            order = torch.from_numpy(rng.permutation(len(X)))
            total = 0.0
            for start in range(0, len(X), self.batch_size):
                idx = order[start:start + self.batch_size]
                loss = torch.mean((net(xt[idx]) - yt[idx]) ** 2)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
            self.loss_curve_.append(total / len(X))
        linear = [m for m in net if isinstance(m, torch.nn.Linear)]
        weights = [m.weight.detach().double().numpy().copy() for m in linear]
        biases = [m.bias.detach().double().numpy().copy() for m in linear]
        # Fold the scaler into the first layer: W (x - m) / s + b = (W / s) x + (b - W m / s).
        weights[0] = weights[0] / scale
        biases[0] = biases[0] - weights[0] @ mean
        self.weights_, self.biases_ = weights, biases
        self.n_features_in_ = X.shape[1]
        return self

    def predict_vector(self, X: np.ndarray) -> np.ndarray:
        """(n, 2) raw (cos, sin) outputs; their length (≈1 where the input is unambiguous) is a confidence."""
        check_is_fitted(self, "weights_")
        X = validate_data(self, X, reset=False, dtype=np.float64)
        h = X
        for w, b in zip(self.weights_[:-1], self.biases_[:-1], strict=True):
            h = np.tanh(h @ w.T + b)
        return h @ self.weights_[-1].T + self.biases_[-1]

    def predict(self, X: np.ndarray) -> np.ndarray:
        v = self.predict_vector(X)
        return np.mod(np.arctan2(v[:, 1], v[:, 0]) / (2 * np.pi), 1.0)

    def score(self, X: np.ndarray, y: np.ndarray, sample_weight: np.ndarray | None = None) -> float:
        return -float(np.sqrt(np.mean(circular_error(self.predict(X), y) ** 2)))

    def export(self) -> dict[str, Any]:
        check_is_fitted(self, "weights_")
        out = {"weights": [w.copy() for w in self.weights_], "biases": [b.copy() for b in self.biases_],
               "params": self.get_params()}
        if getattr(self, "centre_", None) is not None:  # trained on centred angles (samples.fit_centre)
            out["centre"] = np.asarray(self.centre_, dtype=float).copy()
        return out


def save_with_phase_offset(source: str | Path, path: str | Path, phase_offset: float,
                           fit: dict[str, Any]) -> Path:
    """A copy of the phase artifact `source` re-referenced to a site's gait events: its
    `phase_offset` set (net.py), the fit that gave it in the header's metadata; nothing else changes."""
    version = stored_version(source)
    payload, header = load_artifact(source, KIND, version)
    phase_offset = checked_phase_offset(phase_offset)
    meta = {**header.get("meta", {}), "phase_offset": phase_offset, "phase_offset_fit": fit,
            "phase_offset_source_sha256": header.get("sha256")}
    return save_artifact(path, KIND, version, {**payload, "phase_offset": phase_offset}, meta)


def save_model_set(path: str | Path, models: Mapping[tuple[JointName, ...], PhaseRegressor],
                   meta: dict[str, Any], ema_taus: tuple[float, ...] = EMA_TAUS,
                   baselines: Mapping[tuple[JointName, ...], Any] | None = None) -> Path:
    payload = {"ema_taus": list(ema_taus),
               "baselines": {"+".join(joints): pickle.dumps(b, protocol=pickle.HIGHEST_PROTOCOL)
                             for joints, b in (baselines or {}).items()},
               "sets": {"+".join(joints): {"joints": list(joints), **m.export()} for joints, m in models.items()}}
    return save_artifact(path, KIND, VERSION, payload, meta)


