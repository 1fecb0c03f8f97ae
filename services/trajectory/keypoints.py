"""Key points of a gait cycle (the baseline controller's re-ordered 12-point scheme) and their splines.

A joint curve over one cycle (101 samples at 0, 1, ..., 100 %) is reduced to 12 (phase, angle) pairs:
the expected extrema, one inflection point between consecutive extrema, the boundary points at 0 and
100 % (same angle, the cycle closes) and joint-specific extra points placed relative to them. The
trajectory network predicts these 12 pairs; `KeypointSpline` turns them back into a curve.

Extrema and inflections are found on a cubic spline of the samples: roots of its first (second)
derivative, bracketed by sign changes between consecutive samples and refined with `brentq`.

Sign convention: the standard stride table has + = abduction. The baseline's hip-abduction windows
(max in [5, 30] %, min in [55, 80] %) were written for an adduction-positive curve; on the standard
table the early-stance extremum is the adduction *minimum* and the swing one the abduction *maximum*
(see docs/keypoints.md), so the kinds are swapped here and the windows kept.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from shared.errors import ExoError
from shared.keys import JointName

if TYPE_CHECKING:
    from scipy.interpolate import CubicSpline

# scipy is imported where extraction and the non-default spline methods need it: the trajectory
# service loads this module for the reference spline only, and scipy.interpolate costs ~0.5 s of
# start-up (and of every restart after a crash).

N_KEYPOINTS = 12
N_SAMPLES = 101
SAMPLE_PHASE = np.linspace(0.0, 1.0, N_SAMPLES)
MIN_PHASE_GAP = 1e-3  # key points closer than 0.1 % of the cycle make a degenerate spline
METHODS = ("interp", "periodic", "pchip", "periodic_hermite")
SHOULDER_SPEED = 0.5  # a shoulder counts as the missing extremum if its speed is below half the peak
DEFAULT_METHOD = "periodic_hermite"  # lowest measured error on ../shared/data, see docs/keypoints.md

Kind = Literal["max", "min"]


class KeypointError(ExoError, ValueError):
    """A cycle that cannot be reduced to key points (a required extremum is missing, bad input...)."""


@dataclass(frozen=True)
class ExpectedExtremum:
    kind: Kind
    lo: float  # phase window [lo, hi], fraction of the cycle
    hi: float


EXPECTED_EXTREMA: dict[JointName, tuple[ExpectedExtremum, ...]] = {
    "knee_flexion": (ExpectedExtremum("max", 0.00, 0.20), ExpectedExtremum("min", 0.25, 0.60),
                     ExpectedExtremum("max", 0.65, 0.90)),
    "hip_flexion": (ExpectedExtremum("min", 0.40, 0.65), ExpectedExtremum("max", 0.70, 0.97)),
    # kinds swapped against the baseline's adduction-positive windows (module docstring)
    "hip_abduction": (ExpectedExtremum("min", 0.05, 0.30), ExpectedExtremum("max", 0.55, 0.80)),
}


# --- extraction -------------------------------------------------------------------------------------

def _interval_roots(coef: np.ndarray, knots: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Roots of the `order`-th derivative of a cubic PPoly (coefficients `coef` (4, n), breakpoints
    `knots`), one per sample interval where it changes sign, refined with brentq; with a flag per
    root that is True where the derivative falls through zero (a maximum, for order 1)."""
    a, b, c = coef[:3]
    h = np.diff(knots)
    if order == 1:
        left, right = c, (3 * a * h + 2 * b) * h + c
    else:
        left, right = 2 * b, 6 * a * h + 2 * b
    knot_values = np.r_[left, right[-1]]  # one value per knot, so a zero on a knot counts once
    positive = knot_values > 0
    changes = np.flatnonzero(positive[:-1] != positive[1:])
    roots = []
    for i in changes:
        ai, bi, ci = float(a[i]), float(b[i]), float(c[i])
        if order == 1:
            def f(s: float, ai=ai, bi=bi, ci=ci) -> float:
                return (3 * ai * s + 2 * bi) * s + ci
        else:
            def f(s: float, ai=ai, bi=bi) -> float:
                return 6 * ai * s + 2 * bi
        hi = float(h[i])
        fa, fb = f(0.0), f(hi)
        if fa * fb < 0:
            from scipy.optimize import brentq

            roots.append(knots[i] + brentq(f, 0.0, hi, xtol=1e-10))
        else:  # a root on a knot, seen with round-off on one side
            roots.append(knots[i] + (0.0 if abs(fa) <= abs(fb) else hi))
    return np.asarray(roots, dtype=float), positive[changes]


def _select_extrema(spline: CubicSpline, joint: JointName, infl: np.ndarray, infl_falls: np.ndarray,
                    shoulders: bool) -> list[float]:
    """The expected extremum in each window: the highest maximum / lowest minimum among the roots of
    the first derivative there. With `shoulders`, a window without such a root falls back to the
    point where the curve comes closest to stopping (a local minimum of |speed|, i.e. a root of the
    second derivative) if the speed there is below SHOULDER_SPEED of the cycle's peak speed."""
    roots, is_max = _interval_roots(spline.c, spline.x, order=1)
    values = spline(roots)
    infl_speed = spline(infl, 1)
    slowest = ((infl_speed > 0) & ~infl_falls) | ((infl_speed < 0) & infl_falls)
    peak_speed = float(np.abs(spline(SAMPLE_PHASE, 1)).max())
    chosen = []
    for want in EXPECTED_EXTREMA[joint]:
        right_kind = is_max if want.kind == "max" else ~is_max
        cand = np.flatnonzero(right_kind & (roots >= want.lo) & (roots <= want.hi))
        if cand.size:
            best = cand[np.argmax(values[cand])] if want.kind == "max" else cand[np.argmin(values[cand])]
            chosen.append(float(roots[best]))
            continue
        near = np.flatnonzero(slowest & (infl >= want.lo) & (infl <= want.hi)
                              & (np.abs(infl_speed) <= SHOULDER_SPEED * peak_speed))
        if not shoulders or near.size == 0:
            raise KeypointError(f"{joint}: no {want.kind} in [{want.lo:.0%}, {want.hi:.0%}] of the cycle")
        chosen.append(float(infl[near[np.argmin(np.abs(infl_speed[near]))]]))
    return chosen


def _select_inflections(spline: CubicSpline, extrema: list[float], joint: JointName,
                        roots: np.ndarray) -> list[float]:
    """Between consecutive extrema: the inflection of maximum speed if the curve rises, minimum if it falls."""
    speed = spline(roots, 1)
    chosen = []
    for lo, hi in itertools.pairwise(extrema):
        cand = np.flatnonzero((roots > lo) & (roots < hi))
        if cand.size == 0:
            raise KeypointError(f"{joint}: no inflection point between {lo:.1%} and {hi:.1%}")
        rising = spline(hi) > spline(lo)
        best = cand[np.argmax(speed[cand])] if rising else cand[np.argmin(speed[cand])]
        chosen.append(float(roots[best]))
    return chosen


def keypoint_phases(joint: JointName, extrema: list[float], inflections: list[float]) -> np.ndarray:
    """The 12 phases of the re-ordered scheme, in increasing order (A = 0, Z = 1)."""
    A, Z = 0.0, 1.0
    if joint == "knee_flexion":
        e1, e2, e3 = extrema
        u1, u2 = inflections
        return np.array([A, (A + e1) / 2, e1, (e1 + u1) / 2, u1, e2, (e2 + u2) / 2, u2, e3,
                         (e3 + Z) / 2, 0.2 * e3 + 0.8 * Z, Z])
    if joint == "hip_flexion":
        e1, e2 = extrema
        (u1,) = inflections
        # (9 e1 + e2)/10 can pass u1 when the inflection sits early; a continuous clamp keeps it below u1
        x4 = min((9 * e1 + e2) / 10, e1 + 0.9 * (u1 - e1))
        return np.array([A, (9 * A + e1) / 10, (A + e1) / 2, (A + 3 * e1) / 4, e1, x4, u1,
                         (u1 + 3 * e2) / 4, (u1 + 9 * e2) / 10, e2, (e2 + Z) / 2, Z])
    if joint == "hip_abduction":
        e1, e2 = extrema
        (u1,) = inflections
        return np.array([A, (A + e1) / 2, e1, 0.75 * e1 + 0.25 * u1, 0.6 * e1 + 0.4 * u1, (e1 + u1) / 2,
                         0.4 * e1 + 0.6 * u1, u1, e2, (e2 + Z) / 2, (e2 + 4 * Z) / 5, Z])
    raise KeypointError(f"unknown joint {joint!r}")


def extract_keypoints(curve: np.ndarray, joint: JointName, shoulders: bool = True) -> np.ndarray:
    """(101,) curve in any angle unit -> (12, 2) array of (phase in [0, 1], angle in the input unit).

    Phases strictly increase from 0 to 1; the boundary angle is the mean of the first and last samples
    (the cycle closes: first angle == last angle). Raises KeypointError when a required extremum is
    missing or the input is not a finite 101-sample curve. `shoulders=False` is the strict baseline
    (only true extrema); the default also accepts a shoulder (see `_select_extrema`), measured in
    docs/keypoints.md to keep the slow-walking hip cycles the strict rule rejects.
    """
    curve = np.asarray(curve, dtype=float)
    if curve.shape != (N_SAMPLES,):
        raise KeypointError(f"{joint}: expected a ({N_SAMPLES},) curve, got shape {curve.shape}")
    if not np.isfinite(curve).all():
        raise KeypointError(f"{joint}: curve has non-finite samples")
    if joint not in EXPECTED_EXTREMA:
        raise KeypointError(f"unknown joint {joint!r}")
    from scipy.interpolate import CubicSpline

    spline = CubicSpline(SAMPLE_PHASE, curve)
    infl, infl_falls = _interval_roots(spline.c, spline.x, order=2)
    extrema = _select_extrema(spline, joint, infl, infl_falls, shoulders)
    inflections = _select_inflections(spline, extrema, joint, infl)
    phases = keypoint_phases(joint, extrema, inflections)
    if np.any(np.diff(phases) < MIN_PHASE_GAP):
        raise KeypointError(f"{joint}: key points closer than {MIN_PHASE_GAP:.1%} of the cycle: {phases.round(4)}")
    angles = spline(phases)
    angles[0] = angles[-1] = 0.5 * (curve[0] + curve[-1])
    return np.column_stack([phases, angles])


def extract_batch(curves: np.ndarray, joint: JointName, shoulders: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(n, 101) curves -> (key points (m, 12, 2) of the kept cycles, kept mask (n,) bool).

    Rows that are absent (NaN) or lack a required extremum are dropped; `~kept` counts them.
    """
    curves = np.asarray(curves, dtype=float)
    if curves.ndim != 2 or curves.shape[1] != N_SAMPLES:
        raise KeypointError(f"{joint}: expected (n, {N_SAMPLES}) curves, got shape {curves.shape}")
    kept = np.zeros(len(curves), dtype=bool)
    out = []
    for i, curve in enumerate(curves):
        try:
            out.append(extract_keypoints(curve, joint, shoulders))
        except KeypointError:
            continue
        kept[i] = True
    keypoints = np.stack(out) if out else np.empty((0, N_KEYPOINTS, 2))
    return keypoints, kept


# --- reconstruction ---------------------------------------------------------------------------------

def sanitize_keypoints(keypoints: np.ndarray, min_gap: float = MIN_PHASE_GAP) -> np.ndarray:
    """Make predicted key points spline-able: sort by phase, pin the ends to 0 and 1, keep interior
    phases at least `min_gap` apart inside (0, 1), and close the cycle (end angles := their mean)."""
    kp = np.array(keypoints, dtype=float, copy=True)
    if kp.ndim != 2 or kp.shape[1] != 2 or len(kp) < 4 or not np.isfinite(kp).all():
        raise KeypointError(f"expected finite (k >= 4, 2) key points, got {kp.shape}")
    kp = kp[np.argsort(kp[:, 0], kind="stable")]
    k = len(kp)
    phase = np.clip(kp[:, 0], 0.0, 1.0)
    phase[0], phase[-1] = 0.0, 1.0
    for i in range(1, k - 1):  # forward pass: gap to the previous, leave room for the rest
        phase[i] = min(max(phase[i], phase[i - 1] + min_gap), 1.0 - (k - 1 - i) * min_gap)
    kp[:, 0] = phase
    kp[0, 1] = kp[-1, 1] = 0.5 * (kp[0, 1] + kp[-1, 1])
    return kp


def _check_keypoints(kp: np.ndarray) -> None:
    if kp.ndim != 2 or kp.shape[1] != 2 or len(kp) < 4:
        raise KeypointError(f"expected (k >= 4, 2) key points, got shape {kp.shape}")
    if not np.isfinite(kp).all():
        raise KeypointError("key points are not finite")
    phase = kp[:, 0]
    if abs(phase[0]) > 1e-9 or abs(phase[-1] - 1.0) > 1e-9 or np.any(np.diff(phase) <= 0):
        raise KeypointError(f"key point phases must rise strictly from 0 to 1, got {phase.round(4)}")
    span = max(float(kp[:, 1].max() - kp[:, 1].min()), 1e-12)
    if abs(kp[0, 1] - kp[-1, 1]) > 1e-6 * span:
        raise KeypointError(f"cycle does not close: first angle {kp[0, 1]:.6g} != last {kp[-1, 1]:.6g}")


def periodic_spline_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Knot slopes of the periodic C2 cubic spline through (x, y), y[0] == y[-1] (what
    `CubicSpline(bc_type="periodic")` computes, as one small dense solve: several times faster to build)."""
    h = x[1:] - x[:-1]
    delta = (y[1:] - y[:-1]) / h
    n = len(h)  # unknowns m_0 .. m_{n-1}; m_n = m_0
    inv_next = 1.0 / h
    inv_prev = np.empty(n)
    inv_prev[0], inv_prev[1:] = inv_next[-1], inv_next[:-1]
    delta_prev = np.empty(n)
    delta_prev[0], delta_prev[1:] = delta[-1], delta[:-1]
    system = np.diag(2.0 * (inv_prev + inv_next))
    rows = np.arange(n)
    system[rows, rows - 1] += inv_prev  # index -1 wraps to the last column: the periodic coupling
    system[rows[:-1], rows[:-1] + 1] += inv_next[:-1]
    system[n - 1, 0] += inv_next[-1]
    slopes = np.empty(n + 1)
    slopes[:n] = np.linalg.solve(system, 3.0 * (delta_prev * inv_prev + delta * inv_next))
    slopes[n] = slopes[0]
    return slopes


class _Hermite:
    """Piecewise cubic Hermite curve on [x[0], x[-1]] from values and knot slopes (Horner evaluation)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, slopes: np.ndarray) -> None:
        h = np.diff(x)
        delta = np.diff(y) / h
        m0, m1 = slopes[:-1], slopes[1:]
        self.x = x
        self.coef = np.stack([(m0 + m1 - 2 * delta) / h**2, (3 * delta - 2 * m0 - m1) / h, m0, y[:-1]])

    def __call__(self, p: np.ndarray, nu: int = 0) -> np.ndarray:
        i = np.clip(np.searchsorted(self.x, p, side="right") - 1, 0, len(self.x) - 2)
        s = p - self.x[i]
        c3, c2, c1, c0 = self.coef[:, i]
        if nu == 0:
            return ((c3 * s + c2) * s + c1) * s + c0
        return (3 * c3 * s + 2 * c2) * s + c1


class KeypointSpline:
    """A cubic spline through key points, evaluated at any phase (wrapped into [0, 1)).

    Methods: `interp` = baseline `make_interp_spline(k=3)` (not-a-knot ends, slope jumps at 0/100 %);
    `periodic` = periodic cubic spline (value, slope and curvature continuous across 100 % -> 0 %);
    `pchip` = shape-preserving monotone Hermite (no overshoot, not periodic);
    `periodic_hermite` = periodic spline slopes, but zero slope at key points that are local extrema
    (value and slope continuous across the wrap; the default, lowest measured error).
    """

    def __init__(self, keypoints: np.ndarray, method: str = DEFAULT_METHOD) -> None:
        kp = np.asarray(keypoints, dtype=float)
        _check_keypoints(kp)
        if method not in METHODS:
            raise KeypointError(f"unknown spline method {method!r}, choose from {METHODS}")
        self.keypoints = kp
        self.method = method
        x, y = kp[:, 0], kp[:, 1].copy()
        y[-1] = y[0]
        if method == "interp":
            from scipy.interpolate import make_interp_spline

            self._spline = make_interp_spline(x, y, k=3)
        elif method == "pchip":
            from scipy.interpolate import PchipInterpolator

            self._spline = PchipInterpolator(x, y)
        else:
            slopes = periodic_spline_slopes(x, y)
            if method == "periodic_hermite":
                step = y[1:] - y[:-1]  # a knot is a local extremum where the steps around it change sign
                turns = step[:-1] * step[1:] < 0
                slopes[1:-1][turns] = 0.0
                if step[-1] * step[0] < 0:  # the wrap knot (0 == 100 %)
                    slopes[0] = slopes[-1] = 0.0
            self._spline = _Hermite(x, y, slopes)

    @staticmethod
    def _wrap(phase: np.ndarray | float) -> np.ndarray:
        p = np.asarray(phase, dtype=float)
        return np.where((p >= 0.0) & (p <= 1.0), p, np.mod(p, 1.0))

    def __call__(self, phase: np.ndarray | float) -> np.ndarray:
        """Angle at `phase` (fraction of the cycle; values outside [0, 1] wrap)."""
        return np.asarray(self._spline(self._wrap(phase)))

    def derivative(self, phase: np.ndarray | float) -> np.ndarray:
        """d angle / d phase (per unit phase: divide by the period in seconds for a velocity)."""
        return np.asarray(self._spline(self._wrap(phase), 1))


def reconstruct(keypoints: np.ndarray, n: int = N_SAMPLES, method: str = DEFAULT_METHOD) -> np.ndarray:
    """Angles on linspace(0, 1, n) from (12, 2) key points -> (n,), or from (m, 12, 2) -> (m, n)."""
    kp = np.asarray(keypoints, dtype=float)
    phase = np.linspace(0.0, 1.0, n)
    if kp.ndim == 3:
        return np.stack([KeypointSpline(k, method)(phase) for k in kp]) if len(kp) else np.empty((0, n))
    return KeypointSpline(kp, method)(phase)


def relative_rmse(reconstructed: np.ndarray, real: np.ndarray) -> float:
    """RMSE(reconstructed vs real) / (max - min of the real curve), for one curve."""
    rec, ref = np.asarray(reconstructed, dtype=float), np.asarray(real, dtype=float)
    if rec.shape != ref.shape or rec.ndim != 1:
        raise ValueError(f"expected two curves of the same 1-D shape, got {rec.shape} and {ref.shape}")
    span = float(np.ptp(ref))
    if span <= 0:
        raise ValueError("real curve is flat: relative RMSE undefined")
    return float(np.sqrt(np.mean((rec - ref) ** 2)) / span)


def relative_rmse_rows(reconstructed: np.ndarray, real: np.ndarray) -> np.ndarray:
    """Row-wise relative RMSE of (m, n) arrays -> (m,)."""
    rec, ref = np.asarray(reconstructed, dtype=float), np.asarray(real, dtype=float)
    if rec.shape != ref.shape or rec.ndim != 2:
        raise ValueError(f"expected two (m, n) arrays of the same shape, got {rec.shape} and {ref.shape}")
    return np.sqrt(np.mean((rec - ref) ** 2, axis=1)) / np.ptp(ref, axis=1)


# --- report (`exo keypoints report`) -----------------------------------------------------------------

def joint_report(curves: np.ndarray, speeds: np.ndarray, joint: JointName, method: str = DEFAULT_METHOD,
                 shoulders: bool = True) -> tuple[dict, dict]:
    """Metrics of extraction + reconstruction for one joint over the present cycles of a table.

    Returns (JSON-able metrics, arrays for plots). `rejected` counts present cycles without key points.
    """
    import time

    present = np.isfinite(curves).all(axis=1)
    curves, speeds = curves[present], speeds[present]
    start = time.perf_counter()
    kp, kept = extract_batch(curves, joint, shoulders)
    seconds = time.perf_counter() - start
    real = curves[kept]
    rec = reconstruct(kp, method=method)
    err = relative_rmse_rows(rec, real) if len(real) else np.empty(0)
    metrics = {
        "n": int(kept.sum()), "rejected": int((~kept).sum()), "present": int(present.sum()),
        "rel_rmse_mean": float(err.mean()) if err.size else None,
        "rel_rmse_std": float(err.std()) if err.size else None,
        "rel_rmse_max": float(err.max()) if err.size else None,
        "share_over_10pct": float((err > 0.10).mean()) if err.size else None,
        "extraction_s_per_1000": 1000 * seconds / max(len(curves), 1),
    }
    return metrics, {"real": real, "rec": rec, "err": err, "speed": speeds[kept], "kp": kp}


def plot_joint_report(joint: JointName, arrays: dict, out_dir) -> list:
    """best / typical / worst reconstructions and error vs speed, as PNGs in `out_dir`."""
    import matplotlib

    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    err = arrays["err"]
    if not err.size:
        return []
    order = np.argsort(err)
    picks = {"best": order[0], "typical": order[len(order) // 2], "worst": order[-1]}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True)
    pct = np.linspace(0, 100, arrays["real"].shape[1])
    for ax, (name, i) in zip(axes, picks.items(), strict=True):
        ax.plot(pct, arrays["real"][i], "k-", lw=1.5, label="real")
        ax.plot(pct, arrays["rec"][i], "C1--", lw=1.5, label="spline")
        ax.plot(100 * arrays["kp"][i][:, 0], arrays["kp"][i][:, 1], "C0o", ms=4, label="key points")
        ax.set_title(f"{name}: rel RMSE {100 * err[i]:.2f} %, {arrays['speed'][i]:.2f} m/s")
        ax.set_xlabel("gait cycle (%)")
    axes[0].set_ylabel(f"{joint} (deg)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    paths = [out_dir / f"{joint}_reconstructions.png"]
    fig.savefig(paths[0], dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.scatter(arrays["speed"], 100 * err, s=6, alpha=0.5)
    ax.axhline(10, color="r", lw=0.8, ls=":")
    ax.set_xlabel("walking speed (m/s)")
    ax.set_ylabel("relative RMSE (%)")
    ax.set_title(f"{joint}: reconstruction error vs speed")
    fig.tight_layout()
    paths.append(out_dir / f"{joint}_error_vs_speed.png")
    fig.savefig(paths[1], dpi=110)
    plt.close(fig)
    return paths
