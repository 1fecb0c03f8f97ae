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

One anchor cannot tell a constant offset (another joint zero, another marker model) from this cycle's
own deviation near the current phase. The last cycle's measured mean angle can: it is a second linear
observation of the curve, m·a_true (m = `spline.mean_rows`), noisy by how much one cycle's mean differs
from the next (`history_noise`, a variance learnt from the training persons). `condition_on_mean`
applies it first and returns the posterior Σ, which the anchor step then uses:

    a += Σ m (mean − m·a) / (mᵀ Σ m + noise),   Σ -= Σ m mᵀ Σ / (mᵀ Σ m + noise)

so the offset moves the whole curve and the anchor only bends what is left. The shrinkage
mᵀΣm / (mᵀΣm + noise) < 1 keeps a closed loop, whose measured mean is the commanded one, from
integrating its own output.
"""

from __future__ import annotations

import math

import numpy as np

from services.trajectory import spline

RIDGE = 1e-3  # share of the mean residual variance added to Σ's diagonal (keeps every direction open)
MEAN_STEP_MAX = math.radians(20.0)  # a measured mean further than this from the prediction counts as this far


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


def condition_on_mean(keypoints: np.ndarray, mean_angle: np.ndarray, cov: np.ndarray, noise_var: float,
                      offset_var: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 12, 2) key points conditioned on an expected cycle mean per row (NaN: none), and the (n, 11, 11)
    posterior covariance per row (module docstring). `offset_var` widens the prior along a constant
    offset (another angle convention: what the training residuals cannot know)."""
    kp = np.array(keypoints, dtype=float, copy=True)
    mean_angle = np.asarray(mean_angle, dtype=float)
    if len(kp) == 1:  # the control path: one cycle, 2-D operations
        if not (np.isfinite(mean_angle[0]) and np.isfinite(kp).all()):
            return kp, cov[None]
        return _condition_one_on_mean(kp, float(mean_angle[0]), cov + offset_var, noise_var)
    post = np.broadcast_to(cov, (len(kp), *cov.shape)).copy()
    use = np.isfinite(mean_angle) & np.isfinite(kp).all(axis=(1, 2))
    if not use.any():
        return kp, post
    cov = cov + offset_var
    post[use] = cov
    m = free_row(spline.mean_rows(kp[use, :, 0], kp[use, :, 1]))
    innovation = mean_angle[use] - np.einsum("nk,nk->n", m, kp[use, :-1, 1])
    innovation = np.clip(innovation, -MEAN_STEP_MAX, MEAN_STEP_MAX)
    sm = m @ cov
    denom = np.einsum("nk,nk->n", sm, m) + noise_var
    kp[use, :-1, 1] += sm * (innovation / denom)[:, None]
    kp[use, -1, 1] = kp[use, 0, 1]
    post[use] -= np.einsum("ni,nj->nij", sm, sm) / denom[:, None, None]
    return kp, post


def _condition_one_on_mean(kp: np.ndarray, mean_angle: float, cov: np.ndarray,
                           noise_var: float) -> tuple[np.ndarray, np.ndarray]:
    m = free_row(spline.mean_rows(kp[0, :, 0], kp[0, :, 1])[0])
    innovation = min(max(mean_angle - float(m @ kp[0, :-1, 1]), -MEAN_STEP_MAX), MEAN_STEP_MAX)  # rad
    sm = cov @ m
    denom = float(m @ sm) + noise_var
    kp[0, :-1, 1] += sm * (innovation / denom)
    kp[0, -1, 1] = kp[0, 0, 1]
    return kp, (cov - np.outer(sm, sm) / denom)[None]


def condition(keypoints: np.ndarray, phase: np.ndarray, angle: np.ndarray, cov: np.ndarray,
              gain: float = 1.0, noise: float = 0.0) -> np.ndarray:
    """(n, 12, 2) key points conditioned on the current (phase, angle) per row (module docstring);
    `cov` (11, 11), or (n, 11, 11) per row (after `condition_on_mean`)."""
    kp = np.array(keypoints, dtype=float, copy=True)
    if gain == 0 or len(kp) == 0:
        return kp
    if len(kp) == 1:  # the control path: one cycle, plain floats and 1-D operations
        p, a = float(np.asarray(phase).reshape(-1)[0]), float(np.asarray(angle).reshape(-1)[0])
        if math.isfinite(p) and math.isfinite(a) and np.isfinite(kp).all():
            return _condition_one(kp, p, a, cov[0] if cov.ndim == 3 else cov, gain, noise)
    finite = np.isfinite(kp).all(axis=(1, 2)) & np.isfinite(phase) & np.isfinite(angle)
    if not finite.all():  # left for the safety filter to replace
        kp[finite] = condition(kp[finite], phase[finite], angle[finite], cov[finite] if cov.ndim == 3 else cov,
                               gain, noise)
        return kp
    rows = spline.basis(kp[:, :, 0], kp[:, :, 1], np.asarray(phase, dtype=float)[:, None])[:, 0]
    residual = angle - np.einsum("nk,nk->n", rows, kp[:, :, 1])
    b = free_row(rows)
    sb = np.einsum("nk,nkj->nj", b, cov) if cov.ndim == 3 else b @ cov
    denom = np.einsum("nk,nk->n", sb, b) * (1 + noise)
    kp[:, :-1, 1] += gain * sb * (residual / np.maximum(denom, 1e-18))[:, None]
    kp[:, -1, 1] = kp[:, 0, 1]
    return kp


def _condition_one(kp: np.ndarray, phase: float, angle: float, cov: np.ndarray, gain: float,
                   noise: float) -> np.ndarray:
    """`condition` of one finite cycle (1, 12, 2), in place."""
    x, y = kp[0, :, 0], kp[0, :, 1]
    row = spline.row_at(x, y, phase)
    b = free_row(row)
    sb = b @ cov
    denom = max(float(sb @ b) * (1 + noise), 1e-18)
    y[:-1] += sb * (gain * (angle - float(row @ y)) / denom)
    y[-1] = y[0]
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
