"""Anchor conditioning: bend the predicted cycle so it passes through where the joint is now.

The predicted key-point angles a (11 free, the 12th is the first) err from the pilot's true ones by a
residual with covariance Σ (learnt from training residuals: it holds the per-person offset, which is
common to all key points, and the local shape errors). The current position is one exact linear
observation of the true curve: angle = b·a_true, b = the spline's basis row at the current phase. The
best linear correction given that observation (Gaussian conditioning, a Kriging step) is

    a += gain · Σ b (angle − b·a) / (bᵀ Σ b · (1 + noise))

With gain 1 and noise 0 the curve passes exactly through the current position; away from it the
correction fades as the data say it should (a pure offset where the residuals are offsets, local where
they are local). It is also the continuity repair the safety filter uses, so that repair smooths the
whole cycle instead of bending two key points.
"""

from __future__ import annotations

import numpy as np

from services.trajectory import spline

RIDGE = 1e-3  # share of the mean residual variance added to Σ's diagonal (keeps every direction open)


def fit_covariance(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(11, 11) second moment of the key-point angle residuals (true − predicted), (n, 12, 2) inputs."""
    r = np.asarray(true, dtype=float)[:, :-1, 1] - np.asarray(predicted, dtype=float)[:, :-1, 1]
    cov = r.T @ r / max(len(r), 1)
    return cov + RIDGE * max(float(np.trace(cov)) / len(cov), 1e-12) * np.eye(len(cov))


def free_row(row: np.ndarray) -> np.ndarray:
    """A (…, 12) basis row on the 11 free angles (the last key point is the first)."""
    out = row[..., :-1].copy()
    out[..., 0] += row[..., -1]
    return out


def condition(keypoints: np.ndarray, phase: np.ndarray, angle: np.ndarray, cov: np.ndarray,
              gain: float = 1.0, noise: float = 0.0) -> np.ndarray:
    """(n, 12, 2) key points conditioned on the current (phase, angle) per row (module docstring)."""
    kp = np.array(keypoints, dtype=float, copy=True)
    if gain == 0 or len(kp) == 0:
        return kp
    finite = np.isfinite(kp).all(axis=(1, 2)) & np.isfinite(phase) & np.isfinite(angle)
    if not finite.all():  # left for the safety filter to replace
        kp[finite] = condition(kp[finite], phase[finite], angle[finite], cov, gain, noise)
        return kp
    if len(kp) == 1:  # the control path: one cycle, cheap 2-D operations
        rows = spline.row_at(kp[0, :, 0], kp[0, :, 1], float(np.asarray(phase).reshape(-1)[0]))[None]
    else:
        rows = spline.basis(kp[:, :, 0], kp[:, :, 1], np.asarray(phase, dtype=float)[:, None])[:, 0]
    residual = angle - np.einsum("nk,nk->n", rows, kp[:, :, 1])
    b = free_row(rows)
    sb = b @ cov
    denom = np.einsum("nk,nk->n", sb, b) * (1 + noise)
    kp[:, :-1, 1] += gain * sb * (residual / np.maximum(denom, 1e-18))[:, None]
    kp[:, -1, 1] = kp[:, 0, 1]
    return kp


def direction(row: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
    """(12,) angle change that moves the curve at the row's phase by exactly 1 (Σ b / bᵀΣb; a plain
    shift without Σ: the basis rows sum to 1)."""
    if cov is None:
        return np.ones(len(row))
    b = free_row(row)
    sb = cov @ b
    d = np.empty(len(row))
    d[:-1] = sb / max(float(b @ sb), 1e-18)
    d[-1] = d[0]
    return d
