"""Training samples for the phase sub-models: random phases of each cycle's periodic splines.

Inputs as the estimator sees them: angle (deg) and velocity × the estimator's period, which is
d angle / d phase × (period estimate / true stride time). Augmentation, per cycle unless noted:
- period mismatch: the ratio estimate/true is log-normal (σ = `period_sd`, per sample), because
  online the period comes from a model and the estimator's own cadence tracking;
- constant angle offsets per joint (sensor zero, marker placement: the hip flexion of the
  Schreiber table carries a per-subject offset of ~11°, so its σ is the largest);
- amplitude scaling about the cycle mean (people differ in range of motion);
- measurement noise on angle and velocity (per sample).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from services.phase.net import EMA_TAUS, features
from services.phase.playback import cycle_splines, stride_times
from shared.keys import JointName

DEFAULT_OFFSET_SD = {"hip_flexion": 5.0, "hip_abduction": 2.0, "knee_flexion": 2.0}


@dataclass(frozen=True)
class Augment:
    period_sd: float = 0.05
    offset_sd_deg: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_OFFSET_SD))
    amplitude_sd: float = 0.05
    angle_noise_deg: float = 0.3
    velocity_noise: float = 0.03  # relative to the joint's RMS d angle / d phase


NO_AUGMENT = Augment(0.0, {}, 0.0, 0.0, 0.0)


@dataclass
class Samples:
    X: np.ndarray  # (n, 2·joints)
    phase: np.ndarray  # (n,)
    groups: np.ndarray  # subject_key per sample
    speed: np.ndarray  # m/s per sample
    rows: np.ndarray  # row index in the table per sample


def training_samples(df: pd.DataFrame, joints: tuple[JointName, ...], per_cycle: int,
                     rng: np.random.Generator, augment: Augment | None = None,
                     ema_taus: tuple[float, ...] = EMA_TAUS) -> Samples:
    aug = augment or Augment()
    splines = cycle_splines(df, joints, ema_taus)
    n_taus = len(ema_taus)
    periods = stride_times(df)
    xs, ys, rows = [], [], []
    for row, spl in enumerate(splines):
        if spl is None:
            continue
        phase = rng.uniform(0.0, 1.0, per_cycle)
        angle, slope = spl.angle(phase), spl.slope(phase)
        mean = spl.angle(np.linspace(0, 1, 50, endpoint=False)).mean(axis=0)
        scale = 1.0 + aug.amplitude_sd * rng.standard_normal(len(joints))
        offset = np.array([aug.offset_sd_deg.get(j, 0.0) for j in joints]) * rng.standard_normal(len(joints))
        angle = mean + (angle - mean) * scale + offset + aug.angle_noise_deg * rng.standard_normal(angle.shape)
        # EMAs are linear in the angle: the same scale and offset; the filter has removed most noise.
        ema = np.tile(mean, n_taus) + (spl.ema(phase) - np.tile(mean, n_taus)) * np.tile(scale, n_taus)
        ema += np.tile(offset, n_taus) + 0.3 * aug.angle_noise_deg * rng.standard_normal(ema.shape)
        ratio = np.exp(aug.period_sd * rng.standard_normal((per_cycle, 1)))
        rms = np.sqrt(np.mean(slope**2, axis=0))
        velocity = slope * scale * ratio + aug.velocity_noise * rms * rng.standard_normal(slope.shape)
        xs.append(features(angle, velocity, ema, periods[row] * ratio[:, 0]))
        ys.append(phase)
        rows.append(np.full(per_cycle, row))
    if not xs:
        raise ValueError(f"no cycle has all of {joints}")
    rows_all = np.concatenate(rows)
    return Samples(np.vstack(xs), np.mod(np.concatenate(ys), 1.0),
                   df["subject_key"].to_numpy()[rows_all], df["speed_m_s"].to_numpy(dtype=float)[rows_all], rows_all)
