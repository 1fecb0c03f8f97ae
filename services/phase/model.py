"""The learnable part of the phase estimator: joint state → phase on the circle.

`PhaseRegressor` is a scikit-learn style estimator: a small MLP (tanh) trained with torch to output
(cos 2πφ, sin 2πφ), so 0 % and 100 % are the same point and there is no boundary error. Inference
is numpy on the exported weights (the scaler folded into the first layer): no torch on the control
path. Features of one leg, for the joints of a joint set: angles (deg), velocities × period (deg per
cycle), the log of the period (slow walking has another knee pattern), and exponential moving
averages of the angles with time constants `EMA_TAUS` × period: a cheap, speed-invariant history
that tells loading response from pre-swing (both: knee flexing from ~5°) with the knee alone. One
sub-model per joint set; `PhaseModelSet.covering` gives every set the leg can feed (the estimator
sums their (cos, sin) outputs: the knee-only net saw far more cycles than the hip+knee one).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted, check_X_y, validate_data

from shared.artifact import ModelLoadError, load_artifact, save_artifact
from shared.keys import JointName

KIND = "phase"
VERSION = 1
KNEE_ONLY: tuple[JointName, ...] = ("knee_flexion",)
HIP_KNEE: tuple[JointName, ...] = ("hip_flexion", "hip_abduction", "knee_flexion")
JOINT_SETS: tuple[tuple[JointName, ...], ...] = (HIP_KNEE, KNEE_ONLY)  # richest first
EMA_TAUS: tuple[float, ...] = (0.08, 0.2)  # history features: EMA time constants in cycles

__all__ = ["HIP_KNEE", "JOINT_SETS", "KNEE_ONLY", "ModelLoadError", "PhaseModelSet", "PhaseRegressor",
           "circular_error", "features", "load_model_set", "save_model_set"]


def n_features(n_joints: int, n_taus: int) -> int:
    return n_joints * (2 + n_taus) + 1


def features(angle_deg: np.ndarray, velocity_per_cycle: np.ndarray, ema_deg: np.ndarray,
             period_s: np.ndarray) -> np.ndarray:
    """(n, joints·(2 + taus) + 1): angles, velocities × period (deg per cycle), EMAs (tau-major), log period."""
    return np.hstack([np.atleast_2d(angle_deg), np.atleast_2d(velocity_per_cycle), np.atleast_2d(ema_deg),
                      np.log(np.reshape(period_s, (-1, 1)))])


def circular_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Signed error in cycles, wrapped to [-0.5, 0.5): 0.99 vs 0.01 is -0.02, not 0.98."""
    return np.mod(np.asarray(estimate) - np.asarray(truth) + 0.5, 1.0) - 0.5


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
        return {"weights": [w.copy() for w in self.weights_], "biases": [b.copy() for b in self.biases_],
                "params": self.get_params()}


class PhaseNet:
    """Exported weights of one sub-model, evaluated one sample at a time (the control path)."""

    def __init__(self, joints: tuple[JointName, ...], weights: list[np.ndarray], biases: list[np.ndarray],
                 ema_taus: tuple[float, ...] = EMA_TAUS) -> None:
        self.joints = joints
        self.ema_taus = tuple(ema_taus)
        self.weights = [np.ascontiguousarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float64) for b in biases]
        if self.weights[0].shape[1] != n_features(len(joints), len(ema_taus)) or self.weights[-1].shape[0] != 2:
            raise ModelLoadError(f"phase sub-model {'+'.join(joints)}: weight shapes do not match its inputs")

    def vector(self, x: np.ndarray) -> tuple[float, float]:
        h = x
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            h = np.tanh(w @ h + b)
        out = self.weights[-1] @ h + self.biases[-1]
        return float(out[0]), float(out[1])


class PhaseModelSet:
    """Sub-models by joint set; `select(available)` gives the richest one the leg can feed."""

    def __init__(self, nets: Mapping[tuple[JointName, ...], PhaseNet],
                 baselines: Mapping[str, Any] | None = None) -> None:
        if not nets:
            raise ModelLoadError("phase model holds no sub-model")
        self.nets = dict(sorted(nets.items(), key=lambda kv: -len(kv[0])))
        self.baselines = dict(baselines or {})  # the thesis GPR per joint set, for evaluation only

    @property
    def joint_sets(self) -> list[tuple[JointName, ...]]:
        return list(self.nets)

    def covering(self, available: Collection[str]) -> list[PhaseNet]:
        """Every sub-model the leg can feed, richest first (their outputs are combined)."""
        return [net for joints, net in self.nets.items() if all(j in available for j in joints)]

    def select(self, available: Collection[str]) -> PhaseNet | None:
        for joints, net in self.nets.items():
            if all(j in available for j in joints):
                return net
        return None


def save_model_set(path: str | Path, models: Mapping[tuple[JointName, ...], PhaseRegressor],
                   meta: dict[str, Any], ema_taus: tuple[float, ...] = EMA_TAUS,
                   baselines: Mapping[tuple[JointName, ...], Any] | None = None) -> Path:
    payload = {"ema_taus": list(ema_taus),
               "baselines": {"+".join(joints): b for joints, b in (baselines or {}).items()},
               "sets": {"+".join(joints): {"joints": list(joints), **m.export()} for joints, m in models.items()}}
    return save_artifact(path, KIND, VERSION, payload, meta)


def load_model_set(path: str | Path) -> tuple[PhaseModelSet, dict[str, Any]]:
    """The shipped model; raises `ModelLoadError` (missing, corrupt, wrong kind/version, bad shapes)."""
    payload, header = load_artifact(path, KIND, VERSION)
    try:
        taus = tuple(float(x) for x in payload["ema_taus"])
        nets = {tuple(s["joints"]): PhaseNet(tuple(s["joints"]), s["weights"], s["biases"], taus)
                for s in payload["sets"].values()}
    except (KeyError, TypeError, IndexError, AttributeError, ValueError) as exc:
        raise ModelLoadError(f"{path}: phase model payload malformed ({exc}) — retrain with `exo train phase`") from exc
    return PhaseModelSet(nets, payload.get("baselines")), header
