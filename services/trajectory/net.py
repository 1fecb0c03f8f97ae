"""Inference of the key-point network, numpy only: what the trajectory service runs.

`KeypointNet` holds the exported weights of a fitted `model.KeypointRegressor` (scaler, speed prior,
layers) and evaluates the same forward pass and decoding as the torch training (`model.py`), so the
control path imports neither torch nor scikit-learn (start-up, and restart after a crash, stay short).
Inputs are `FEATURES` in order (`make_inputs` builds one row); outputs are (n, 12, 2) key points,
valid by construction (see `model.py`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

N_KEYPOINTS = 12  # the key-point scheme of services/trajectory/keypoints.py
MIN_GAP = 1e-3  # smallest phase increment between key points (keypoints.MIN_PHASE_GAP)
NEGATIVE_SLOPE = 0.01  # LeakyReLU, as the baseline
# Input columns, in this order. sex: 1 = M, 0 = F. anchor = the joint's current (phase, angle in rad).
FEATURES = ("age_years", "sex_male", "height_m", "mass_kg", "speed_m_s", "anchor_phase", "anchor_angle_rad")
ANCHOR_PHASE = FEATURES.index("anchor_phase")
SPEED = FEATURES.index("speed_m_s")
SPEED_CACHE_SIZE = 64  # speeds whose prior (prior-only nets: key points) a KeypointNet keeps
_NON_PHASE = [i for i in range(len(FEATURES)) if i != ANCHOR_PHASE]


def encode_inputs(X: np.ndarray, x_mean: np.ndarray, x_scale: np.ndarray) -> np.ndarray:
    """Standardise the inputs; the anchor phase is periodic, so it enters as sin/cos instead."""
    z = np.empty((len(X), len(FEATURES) + 1))
    z[:, :-2] = ((X - x_mean) / x_scale)[:, _NON_PHASE]
    angle = 2 * np.pi * X[:, ANCHOR_PHASE]
    z[:, -2], z[:, -1] = np.sin(angle), np.cos(angle)
    return z


def phase_logits(phases: np.ndarray) -> np.ndarray:
    """Inverse of the phase decoding: (n, 12) phases -> (n, 11) logits (up to a constant)."""
    inc = (np.diff(phases, axis=1) - MIN_GAP) / (1 - (N_KEYPOINTS - 1) * MIN_GAP)
    return np.log(np.maximum(inc, 1e-6))


def speed_prior(grid: np.ndarray, logits: np.ndarray, angles: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Prior outputs (n, 22) at `speed`, linear on the grid, clamped outside it."""
    return _interpolate(grid, np.hstack([logits, angles]), speed)


def _interpolate(grid: np.ndarray, table: np.ndarray, speed: np.ndarray) -> np.ndarray:
    if len(grid) == 1:
        return np.repeat(table, len(speed), axis=0)
    v = np.minimum(np.maximum(speed, grid[0]), grid[-1])
    i = np.minimum(np.maximum(grid.searchsorted(v) - 1, 0), len(grid) - 2)
    t = ((v - grid[i]) / (grid[i + 1] - grid[i]))[:, None]
    return (1 - t) * table[i] + t * table[i + 1]


def decode_outputs(out: np.ndarray, prior: np.ndarray, angle_scale: np.ndarray) -> np.ndarray:
    """Network outputs (n, 22) + speed prior (n, 22) -> key points (n, 12, 2) (twin of the torch decode)."""
    logits = out[:, : N_KEYPOINTS - 1] + prior[:, : N_KEYPOINTS - 1]
    angles = out[:, N_KEYPOINTS - 1:] * angle_scale + prior[:, N_KEYPOINTS - 1:]
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    inc = MIN_GAP + (1 - (N_KEYPOINTS - 1) * MIN_GAP) * e / e.sum(axis=1, keepdims=True)
    phase = np.zeros((len(out), N_KEYPOINTS))
    phase[:, 1:-1] = np.cumsum(inc, axis=1)[:, :-1]
    phase[:, -1] = 1.0
    angle = np.empty((len(out), N_KEYPOINTS))
    angle[:, :-1] = angles
    angle[:, -1] = angle[:, 0]
    return np.stack([phase, angle], axis=2)


def _decode_one(out: np.ndarray, prior: np.ndarray, angle_scale: np.ndarray) -> np.ndarray:
    """`decode_outputs` of one row (1-D arrays: the control path), (1, 12, 2)."""
    logits = out[: N_KEYPOINTS - 1] + prior[: N_KEYPOINTS - 1]
    e = np.exp(logits - logits.max())
    inc = (1 - (N_KEYPOINTS - 1) * MIN_GAP) / e.sum() * e + MIN_GAP
    kp = np.empty((1, N_KEYPOINTS, 2))
    kp[0, 0, 0], kp[0, -1, 0] = 0.0, 1.0
    np.cumsum(inc[:-1], out=kp[0, 1:-1, 0])
    kp[0, :-1, 1] = out[N_KEYPOINTS - 1:] * angle_scale + prior[N_KEYPOINTS - 1:]
    kp[0, -1, 1] = kp[0, 0, 1]
    return kp


def forward_numpy(weights: list[tuple[np.ndarray, np.ndarray]], h: np.ndarray) -> np.ndarray:
    for i, (W, b) in enumerate(weights):
        h = h @ W + b
        if i < len(weights) - 1:
            h = np.maximum(h, NEGATIVE_SLOPE * h)  # LeakyReLU (slope < 1)
    return h


class KeypointNet:
    """Inference-only twin of a fitted `KeypointRegressor`: numpy weights and scalers, picklable."""

    def __init__(self, weights: list[tuple[np.ndarray, np.ndarray]], x_mean: np.ndarray, x_scale: np.ndarray,
                 angle_scale: np.ndarray, prior_speed: np.ndarray, prior_logits: np.ndarray,
                 prior_angles: np.ndarray) -> None:
        self.weights = [(np.asarray(W, dtype=float), np.asarray(b, dtype=float)) for W, b in weights]
        self.x_mean = np.asarray(x_mean, dtype=float)
        self.x_scale = np.asarray(x_scale, dtype=float)
        self.angle_scale = np.asarray(angle_scale, dtype=float)
        self.prior_speed = np.asarray(prior_speed, dtype=float)
        self.prior_logits = np.asarray(prior_logits, dtype=float)
        self.prior_angles = np.asarray(prior_angles, dtype=float)
        if self.weights[0][0].shape[0] != len(FEATURES) + 1 or self.weights[-1][0].shape[1] != 2 * (N_KEYPOINTS - 1):
            raise ValueError("network weights do not match the key-point model's input/output layout")
        # A zero output layer (the `epochs: 0` candidate: the speed prior alone) outputs 0 for any input.
        self.prior_only = not any(np.any(a) for a in self.weights[-1])
        # The control path regenerates one row at a time, at every new cycle, mostly at an unchanged
        # speed: the speed prior (and, prior-only, the whole key-point set) is kept per speed.
        self._by_speed: dict[float, tuple[np.ndarray, np.ndarray | None]] = {}
        self._prior_table = np.hstack([self.prior_logits, self.prior_angles])
        # For one row, the input scaler folded into the first layer: the raw inputs (phase as sin/cos)
        # enter it directly (the same affine map, fewer operations).
        (W, b), scale = self.weights[0], self.x_scale[_NON_PHASE]
        folded = W.copy()
        folded[:-2] /= scale[:, None]
        self._one_row_layers = [(folded, b - (self.x_mean[_NON_PHASE] / scale) @ W[:-2]), *self.weights[1:]]

    def predict(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if len(X) == 1:
            prior, prior_keypoints = self._kept(X)
            if prior_keypoints is not None:
                return prior_keypoints.copy()
            row = X[0].tolist()
            angle = 2 * math.pi * row[ANCHOR_PHASE]
            del row[ANCHOR_PHASE]
            sin, cos = (math.sin(angle), math.cos(angle)) if math.isfinite(angle) else (math.nan, math.nan)
            out = forward_numpy(self._one_row_layers, np.array([*row, sin, cos]))  # (NaN as np.sin gives)
            return _decode_one(out, prior[0], self.angle_scale)
        out = forward_numpy(self.weights, encode_inputs(X, self.x_mean, self.x_scale))
        return decode_outputs(out, self._prior(X), self.angle_scale)

    def _kept(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(speed prior, prior-only key points or None) of a one-row input, kept per speed."""
        speed = float(X[0, SPEED])
        hit = self._by_speed.get(speed)
        if hit is None:
            if len(self._by_speed) >= SPEED_CACHE_SIZE:
                self._by_speed.clear()
            prior = self._prior(X)
            zero = np.zeros(2 * (N_KEYPOINTS - 1))
            hit = self._by_speed[speed] = (prior, _decode_one(zero, prior[0], self.angle_scale)
                                           if self.prior_only else None)
        return hit

    def clear_cache(self) -> None:
        self._by_speed.clear()

    def _prior(self, X: np.ndarray) -> np.ndarray:
        return _interpolate(self.prior_speed, self._prior_table, X[:, SPEED])

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays (the artifact payload); `KeypointNet(**d)` rebuilds it."""
        return {"weights": list(self.weights), "x_mean": self.x_mean, "x_scale": self.x_scale,
                "angle_scale": self.angle_scale, "prior_speed": self.prior_speed, "prior_logits": self.prior_logits,
                "prior_angles": self.prior_angles}


def make_inputs(age_years: float, sex: str, height_m: float, mass_kg: float, speed_m_s: float,
                anchor_phase: float, anchor_angle_rad: float) -> np.ndarray:
    """One input row in `FEATURES` order."""
    return np.array([[age_years, 1.0 if sex == "M" else 0.0, height_m, mass_kg, speed_m_s,
                      anchor_phase, anchor_angle_rad]])
