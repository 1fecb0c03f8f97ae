"""Fast, batched twin of `keypoints.KeypointSpline` (method `periodic_hermite`) as a linear basis.

At fixed key-point phases the spline is linear in the key-point angles: the periodic C2 slopes are a
linear map of the angles (one small solve that depends on the phases only), and `periodic_hermite`
zeroes the slopes at key points that are local extrema — a mask that depends on the angles' step
signs. So for given phases and mask, the curve on any phase grid is `basis @ angles`. Repairs that
move angles (shift, clamp, compress, anchor conditioning) become array operations on that basis
instead of spline rebuilds, and many cycles evaluate at once (evaluation, training).

`keypoints.KeypointSpline` stays the reference: `safety.is_safe` checks with it, and the tests compare
this module with it to round-off.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import OrderedDict
from itertools import pairwise

import numpy as np

N_KEYPOINTS = 12
_K = N_KEYPOINTS - 1  # free slopes / free angles (the last key point is the first one)
_ROWS = np.arange(_K)
_PREV, _NEXT = (_ROWS - 1) % _K, (_ROWS + 1) % _K
# Flat indices of the one-cycle slope system (_K x _K, cyclic tridiagonal) and its right-hand side
# (_K x 12): fewer, larger numpy operations on the control path.
_SYS_DIAG, _SYS_PREV, _SYS_NEXT = _ROWS * _K + _ROWS, _ROWS * _K + _PREV, _ROWS * _K + _NEXT
_RHS_PREV, _RHS_PREV1 = _ROWS * N_KEYPOINTS + _PREV, _ROWS * N_KEYPOINTS + _PREV + 1
_RHS_DIAG, _RHS_NEXT = _ROWS * N_KEYPOINTS + _ROWS, _ROWS * N_KEYPOINTS + _ROWS + 1


def slope_operator(x: np.ndarray) -> np.ndarray:
    """(n, 12) phases -> (n, 12, 12) S with slopes = S @ angles of the periodic C2 spline
    (`keypoints.periodic_spline_slopes`), last slope = first."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    n = len(x)
    h = np.diff(x, axis=1)  # (n, 11)
    inv_next = 1.0 / h
    inv_prev = np.roll(inv_next, 1, axis=1)
    rows = np.arange(_K)
    system = np.zeros((n, _K, _K))
    system[:, rows, rows] = 2.0 * (inv_prev + inv_next)
    system[:, rows, (rows - 1) % _K] += inv_prev
    system[:, rows, (rows + 1) % _K] += inv_next
    # rhs_k = 3 (delta_{k-1} / h_{k-1} + delta_k / h_k), delta_k = (y_{k+1} - y_k) / h_k (k-1 wraps)
    rhs = np.zeros((n, _K, N_KEYPOINTS))
    w_prev, w_next = 3.0 * inv_prev**2, 3.0 * inv_next**2
    prev = (rows - 1) % _K
    rhs[:, rows, prev] -= w_prev
    rhs[:, rows, prev + 1] += w_prev
    rhs[:, rows, rows] -= w_next
    rhs[:, rows, rows + 1] += w_next
    slopes = np.linalg.solve(system, rhs)  # (n, 11, 12)
    return np.concatenate([slopes, slopes[:, :1]], axis=1)


CACHE_SIZE = 32  # phase sets kept: 3 joints x 2 legs x (network, fallback), with room for speed changes
_operators: OrderedDict[bytes, tuple[np.ndarray, dict]] = OrderedDict()
_operators_lock = threading.Lock()


def _cached(x: np.ndarray) -> tuple[np.ndarray, dict]:
    """(slope operator, grid weights by grid) of one phase set, least recently used out. The generator,
    the safety filter and the service's spline share phases; and where the key points are the speed
    prior alone (knee and hip flexion: `meta.chosen`), the phases depend only on the speed, so both
    legs and every cycle at that speed reuse one solve."""
    key = x.tobytes()
    with _operators_lock:
        hit = _operators.get(key)
        if hit is not None:
            _operators.move_to_end(key)
            return hit
    hit = (_slope_operator_uncached(x), {})
    with _operators_lock:
        _operators[key] = hit
        if len(_operators) > CACHE_SIZE:
            _operators.popitem(last=False)
    return hit


def clear_cache() -> None:
    """Forget every cached phase set (benchmarks measure the cold path with it)."""
    with _operators_lock:
        _operators.clear()


def _slope_operator_one(x: np.ndarray) -> np.ndarray:
    """`slope_operator` for one cycle (2-D arrays: a fraction of the batched version's overhead)."""
    return _cached(x)[0]


def _slope_operator_uncached(x: np.ndarray) -> np.ndarray:
    """`slope_operator` of one cycle, the same system (the batched version is the reference)."""
    inv_next = 1.0 / (x[1:] - x[:-1])
    inv_prev = inv_next[_PREV]
    system = np.zeros(_K * _K)
    system[_SYS_DIAG] = 2.0 * (inv_prev + inv_next)
    system[_SYS_PREV] = inv_prev  # (k, k-1) and (k, k+1) never coincide with the diagonal: _K > 2
    system[_SYS_NEXT] = inv_next
    rhs = np.zeros(_K * N_KEYPOINTS)
    w_prev, w_next = 3.0 * inv_prev * inv_prev, 3.0 * inv_next * inv_next
    rhs[_RHS_PREV] = -w_prev
    rhs[_RHS_DIAG] = -w_next
    rhs[_RHS_PREV1] += w_prev  # (k, k) for k > 0, (0, 11) for k = 0
    rhs[_RHS_NEXT] += w_next
    slopes = np.linalg.solve(system.reshape(_K, _K), rhs.reshape(_K, N_KEYPOINTS))
    out = np.empty((N_KEYPOINTS, N_KEYPOINTS))
    out[:_K], out[_K] = slopes, slopes[0]
    out.flags.writeable = False  # shared through the cache
    return out


_STEP_BEFORE = _PREV  # the step into key point k (k = 0: the wrap, step 10)


def _turning_one(y: np.ndarray) -> np.ndarray:
    """`turning_mask` of one cycle."""
    step = y[1:] - y[:-1]
    mask = np.empty(N_KEYPOINTS, dtype=bool)
    np.less(step * step[_STEP_BEFORE], 0.0, out=mask[:_K])
    mask[_K] = mask[0]
    return mask


def turning_mask(y: np.ndarray) -> np.ndarray:
    """(n, 12) angles -> (n, 12) bool: knots whose slope `periodic_hermite` sets to zero (local extrema)."""
    y = np.atleast_2d(y)
    step = np.diff(y, axis=1)
    mask = np.zeros(y.shape, dtype=bool)
    mask[:, 1:-1] = step[:, :-1] * step[:, 1:] < 0
    wrap = step[:, -1] * step[:, 0] < 0
    mask[:, 0] |= wrap
    mask[:, -1] |= wrap
    return mask


def basis(x: np.ndarray, y: np.ndarray, t: np.ndarray, nu: int = 0,
          slopes: np.ndarray | None = None) -> np.ndarray:
    """Rows of the spline's linear map: (n, g, 12) B with curve(t) = B @ y (nu = 1: d/dphase).

    x, y: (n, 12) key-point phases and angles (y sets the extremum mask); t: (g,) or (n, g) phases in
    [0, 1]. `slopes`: a precomputed `slope_operator(x)`."""
    return basis_pair(x, y, t, slopes)[nu]


def basis_pair(x: np.ndarray, y: np.ndarray, t: np.ndarray,
               slopes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(value basis, d/dphase basis), each (n, g, 12), sharing one slope solve and interval search."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    n = len(x)
    t = np.broadcast_to(np.asarray(t, dtype=float), (n, np.shape(t)[-1]))
    S = slope_operator(x) if slopes is None else slopes
    S = np.where(turning_mask(y)[:, :, None], 0.0, S)
    if n == 1:
        i = np.clip(np.searchsorted(x[0], t[0], side="right") - 1, 0, _K - 1)[None]
    else:
        i = (t[:, :, None] >= x[:, None, 1:-1]).sum(axis=2)  # interval index
    rows = np.arange(n)[:, None]
    x0 = x[rows, i]
    h = x[rows, i + 1] - x0
    u = (t - x0) / h
    uu = u * u
    S0, S1 = S[rows, i], S[rows, i + 1]
    a1 = uu * (3 - 2 * u)
    value = (h * u * (1 - u) ** 2)[:, :, None] * S0 + (h * uu * (u - 1))[:, :, None] * S1
    da1 = 6 * u * (1 - u) / h
    slope = (1 - u * (4 - 3 * u))[:, :, None] * S0 + (u * (3 * u - 2))[:, :, None] * S1
    nn, gg = np.indices(i.shape)
    value[nn, gg, i] += 1 - a1
    value[nn, gg, i + 1] += a1
    slope[nn, gg, i] -= da1
    slope[nn, gg, i + 1] += da1
    return value, slope


def evaluate(keypoints: np.ndarray, t: np.ndarray, nu: int = 0) -> np.ndarray:
    """Curves of (n, 12, 2) key points at phases t ((g,) or (n, g)) -> (n, g)."""
    kp = np.asarray(keypoints, dtype=float)
    return np.einsum("ngk,nk->ng", basis(kp[:, :, 0], kp[:, :, 1], t, nu), kp[:, :, 1])


class CurveOps:
    """One cycle's phases fixed: the spline as cheap linear operations on its 12 angles.

    Built once per set of key-point phases (one 11 x 11 solve); `profile(y)` evaluates value and
    d/dphase on a fixed grid, `row(phase, y)` is the basis row at one phase (curve(phase) = row @ y).
    The extremum mask of `periodic_hermite` is applied per call from `y`, so a repair that changes
    which key points are extrema (a clamp) stays exact."""

    def __init__(self, x: np.ndarray, grid: np.ndarray) -> None:
        x = np.asarray(x, dtype=float)
        self.x = x
        self.S, by_grid = _cached(x)  # (12, 12)
        self.grid = grid
        key = grid.tobytes()
        self._w = by_grid.get(key) or by_grid.setdefault(key, _grid_weights(x, grid))

    def slopes(self, y: np.ndarray) -> np.ndarray:
        m = self.S @ y
        m[_turning_one(y)] = 0.0
        return m

    def profile(self, y: np.ndarray, m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(value, d/dphase) on the grid; `m`: `slopes(y)`, where the caller has them."""
        i, a0, a1, b0, b1, c0, c1, d0, d1 = self._w
        if m is None:
            m = self.slopes(y)
        y0, y1, m0, m1 = y[i], y[i + 1], m[i], m[i + 1]
        return a0 * y0 + a1 * y1 + b0 * m0 + b1 * m1, c0 * y0 + c1 * y1 + d0 * m0 + d1 * m1

    def row(self, phase: float, y: np.ndarray) -> np.ndarray:
        """(12,) basis row at `phase` for the extremum mask of `y`."""
        return _row(self.x, self.S, phase, y)

    def point(self, phase: float) -> tuple[int, float, float, float, float]:
        """Hermite weights of one phase: curve(phase) = a0 y[i] + a1 y[i+1] + b0 m[i] + b1 m[i+1]
        (m = `slopes(y)`): a point that many candidate angles are checked at."""
        return _point_weights(self.x, phase)


def _grid_weights(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Hermite weights of the phases `t` on the intervals of `x` (what `CurveOps.profile` combines)."""
    i = x.searchsorted(t, side="right") - 1
    np.minimum(np.maximum(i, 0, out=i), _K - 1, out=i)
    x0 = x[i]
    h = x[i + 1] - x0
    u = (t - x0) / h
    v = 1 - u
    uu = u * u
    a1 = uu * (3 - 2 * u)
    da1 = 6 * u * v / h
    weights = (i, 1 - a1, a1, h * u * v * v, h * uu * (u - 1), -da1, da1, 1 - u * (4 - 3 * u),
               u * (3 * u - 2))
    for w in weights:
        w.flags.writeable = False  # shared through the cache
    return weights


def mean_rows(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(n, 12) rows of the cycle mean: mean over the cycle of the spline = row @ y, exactly (a cubic
    Hermite piece of width h integrates to h (y0 + y1) / 2 + h² (m0 − m1) / 12; x spans [0, 1])."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    y = np.atleast_2d(np.asarray(y, dtype=float))
    if len(x) == 1:  # the control path: one cycle, its row cached with the phase set's slope operator
        S1, by_grid = _cached(x[0])
        mask = _turning_one(y[0])
        key = b"mean" + mask.tobytes()
        row = by_grid.get(key)
        if row is None:
            trapezoid, slope_weights = _mean_weights(x[0])
            row = by_grid[key] = trapezoid + np.where(mask, 0.0, slope_weights) @ S1
            row.flags.writeable = False  # shared through the cache
        return row[None]
    trapezoid, slope_weights = _mean_weights(x)
    slope_weights = np.where(turning_mask(y), 0.0, slope_weights)  # slopes = S @ y, extrema flat
    return trapezoid + np.einsum("nk,nkj->nj", slope_weights, slope_operator(x))


def _mean_weights(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(trapezoid weights of the angles, weights of the slopes) of the cycle mean for the phases x
    (..., 12): mean = trapezoid @ y + slope_weights @ m (the h² (m0 − m1) / 12 terms, by slope)."""
    h = x[..., 1:] - x[..., :-1]
    trapezoid = np.zeros(x.shape)
    trapezoid[..., :-1] += h / 2
    trapezoid[..., 1:] += h / 2
    c = np.zeros(x.shape)
    c[..., :-1] = h * h / 12
    slope_weights = c.copy()
    slope_weights[..., 1:] -= c[..., :-1]
    return trapezoid, slope_weights


def row_at(x: np.ndarray, y: np.ndarray, phase: float) -> np.ndarray:
    """(12,) basis row of one cycle at one phase (curve(phase) = row @ y)."""
    return _row(np.asarray(x, dtype=float), _slope_operator_one(np.asarray(x, dtype=float)), phase, y)


def _point_weights(x: np.ndarray, phase: float) -> tuple[int, float, float, float, float]:
    i = min(max(int(x.searchsorted(phase, side="right")) - 1, 0), _K - 1)
    h = float(x[i + 1] - x[i])
    u = (phase - float(x[i])) / h
    a1 = u * u * (3 - 2 * u)
    return i, 1 - a1, a1, h * u * (1 - u) ** 2, h * u * u * (u - 1)


def _row(x: np.ndarray, slopes: np.ndarray, phase: float, y: np.ndarray) -> np.ndarray:
    i, a0, a1, b0, b1 = _point_weights(x, phase)
    mask = _turning_one(y)
    r = (0.0 if mask[i] else b0) * slopes[i] + (0.0 if mask[i + 1] else b1) * slopes[i + 1]
    r[i] += a0
    r[i + 1] += a1
    return r


class PeriodicSpline:
    """`KeypointSpline(kp)` (periodic_hermite) for the control path: same curve, built from the shared
    slope operator (no second solve when the safety filter just used the same phases)."""

    def __init__(self, keypoints: np.ndarray) -> None:
        kp = np.asarray(keypoints, dtype=float)
        x_list: list[float] = kp[:, 0].tolist() if kp.shape == (N_KEYPOINTS, 2) else []
        if (not x_list or not all(map(math.isfinite, x_list + kp[:, 1].tolist()))
                or any(b <= a for a, b in pairwise(x_list))):
            raise ValueError(f"expected finite (12, 2) key points with rising phases, got {kp.shape}")
        x, y = kp[:, 0].copy(), kp[:, 1].copy()
        y[-1] = y[0]
        m = _slope_operator_one(x) @ y
        m[_turning_one(y)] = 0.0
        h = x[1:] - x[:-1]
        delta = (y[1:] - y[:-1]) / h
        m0, m1 = m[:-1], m[1:]
        self.keypoints = kp
        self.x = x
        self.coef = np.empty((4, _K))
        self.coef[0] = (m0 + m1 - 2 * delta) / (h * h)
        self.coef[1] = (3 * delta - 2 * m0 - m1) / h
        self.coef[2], self.coef[3] = m0, y[:-1]
        self._x_list = x_list  # plain floats for `at`
        self._rows: list[tuple[float, float, float, float]] = [tuple(r) for r in self.coef.T.tolist()]

    def at(self, phase: float) -> tuple[float, float]:
        """Value and d/dphase at one phase, in plain floats: the 200 Hz setpoint path, where numpy's
        per-call overhead on scalars was most of the cost (the same numbers as `__call__` and
        `derivative`, tested)."""
        p = phase if 0.0 <= phase <= 1.0 else phase % 1.0
        i = min(max(bisect.bisect_right(self._x_list, p) - 1, 0), _K - 1)
        c3, c2, c1, c0 = self._rows[i]
        s = p - self._x_list[i]
        return ((c3 * s + c2) * s + c1) * s + c0, (3 * c3 * s + 2 * c2) * s + c1

    def _locate(self, phase: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(phase, dtype=float)
        p = np.where((p >= 0.0) & (p <= 1.0), p, np.mod(p, 1.0))
        i = np.clip(np.searchsorted(self.x, p, side="right") - 1, 0, _K - 1)
        return i, p - self.x[i]

    def __call__(self, phase: np.ndarray | float) -> np.ndarray:
        i, s = self._locate(phase)
        c3, c2, c1, c0 = self.coef[:, i]
        return ((c3 * s + c2) * s + c1) * s + c0

    def derivative(self, phase: np.ndarray | float) -> np.ndarray:
        i, s = self._locate(phase)
        c3, c2, c1, _ = self.coef[:, i]
        return (3 * c3 * s + 2 * c2) * s + c1
