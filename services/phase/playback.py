"""Gait cycles as periodic curves: the one source of training samples and evaluation streams.

A stored cycle (101 samples, heel strike to heel strike) does not close exactly (the next heel
strike lands a degree or two away from the first). `cycle_splines` spreads that mismatch as a
linear ramp centred on the cycle, so both ends meet at their mean, and fits a periodic cubic
spline per joint. Velocity is then `d angle / d phase / stride_time_s`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.interpolate import CubicSpline

from shared.gaitdata import N_SAMPLES, joint_curves, joint_present
from shared.keys import JointName

# Fallback stride time where `stride_time_s` is missing: T = A * speed**B (speed in m/s), a
# power law fitted by least squares on log T over the 1942 cycles of the Schreiber 2019 and
# Moissenet 2019 tables that have both (see docs/phase.md), clamped to the config's period range.
FALLBACK_T_A = 1.227
FALLBACK_T_B = -0.620


def fallback_stride_time(speed_m_s: float, min_s: float = 0.7, max_s: float = 5.0) -> float:
    if not np.isfinite(speed_m_s) or speed_m_s <= 0:
        return float(np.clip(FALLBACK_T_A, min_s, max_s))
    return float(np.clip(FALLBACK_T_A * speed_m_s**FALLBACK_T_B, min_s, max_s))


def stride_times(df: pd.DataFrame, min_s: float = 0.7, max_s: float = 5.0) -> np.ndarray:
    """Each cycle's duration: `stride_time_s`, else the fallback rule from its speed."""
    stored = df["stride_time_s"].to_numpy(dtype=float)
    speeds = df["speed_m_s"].to_numpy(dtype=float)
    return np.array([t if np.isfinite(t) and t > 0 else fallback_stride_time(v, min_s, max_s)
                     for t, v in zip(stored, speeds, strict=True)])


def close_cycle(curve: np.ndarray) -> np.ndarray:
    """(.., 101) curve whose last sample equals its first: the end mismatch spread linearly."""
    gap = curve[..., -1:] - curve[..., :1]
    ramp = np.linspace(-0.5, 0.5, curve.shape[-1])
    closed = curve - gap * ramp
    closed[..., -1] = closed[..., 0]
    return closed


def ema_of_cycle(closed: np.ndarray, tau_cycles: float) -> np.ndarray:
    """Steady state of an exponential moving average (time constant `tau_cycles` × period) run over
    the periodic curve (.., 101): exact in the Fourier domain, H_k = 1 / (1 + i 2πk τ)."""
    body = closed[..., :-1]
    k = np.fft.fftfreq(body.shape[-1], d=1.0 / body.shape[-1])
    out = np.fft.ifft(np.fft.fft(body, axis=-1) / (1.0 + 2j * np.pi * k * tau_cycles), axis=-1).real
    return np.concatenate([out, out[..., :1]], axis=-1)


class CycleSplines:
    """Periodic splines of one cycle's joints: angle (deg), d angle / d phase (deg per cycle) and the
    joint angle's EMAs with time constants `ema_taus` (in cycles): the estimator's history features."""

    def __init__(self, curves_deg: dict[JointName, np.ndarray], ema_taus: tuple[float, ...] = ()) -> None:
        self.joints: tuple[JointName, ...] = tuple(curves_deg)
        self.ema_taus = tuple(ema_taus)
        grid = np.linspace(0.0, 1.0, N_SAMPLES)
        closed = np.stack([close_cycle(np.asarray(curves_deg[j], float)) for j in self.joints])  # (joints, 101)
        channels = [closed] + [ema_of_cycle(closed, tau) for tau in self.ema_taus]
        self._spline = CubicSpline(grid, np.concatenate(channels).T, bc_type="periodic")
        self._derivative = self._spline.derivative()
        self._n = len(self.joints)

    def angle(self, phase: np.ndarray) -> np.ndarray:
        """(n, joints) degrees at phases (wrapped to [0, 1))."""
        return self._spline(np.mod(phase, 1.0))[..., : self._n]

    def slope(self, phase: np.ndarray) -> np.ndarray:
        """(n, joints) d angle / d phase in degrees per cycle."""
        return self._derivative(np.mod(phase, 1.0))[..., : self._n]

    def ema(self, phase: np.ndarray) -> np.ndarray:
        """(n, joints × len(ema_taus)) steady-state EMAs of the angles, tau-major (all joints of tau 0, ...)."""
        return self._spline(np.mod(phase, 1.0))[..., self._n:]


def cycle_splines(df: pd.DataFrame, joints: tuple[JointName, ...],
                  ema_taus: tuple[float, ...] = ()) -> list[CycleSplines | None]:
    """One `CycleSplines` per row over `joints`; None where a joint is absent from that row."""
    curves = {j: joint_curves(df, j) for j in joints}
    present = np.all([joint_present(df, j) for j in joints], axis=0)
    return [CycleSplines({j: curves[j][i] for j in joints}, ema_taus) if present[i] else None for i in range(len(df))]


def play_cycle(splines: CycleSplines, stride_time_s: float, rate_hz: float = 100.0,
               repetitions: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Play a cycle `repetitions` times in a row at `rate_hz`, as a joint encoder would see it.

    Returns (t_s, true_phase, angle_deg (n, joints), velocity_deg_s (n, joints)).
    """
    n = round(repetitions * stride_time_s * rate_hz)
    t = np.arange(n) / rate_hz
    phase = np.mod(t / stride_time_s, 1.0)
    return t, phase, splines.angle(phase), splines.slope(phase) / stride_time_s
