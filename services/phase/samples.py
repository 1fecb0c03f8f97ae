"""Training samples for the phase sub-models: random phases of each cycle's periodic splines.

Inputs as the estimator sees them: angle (deg) and velocity × the estimator's period, which is
d angle / d phase × (period estimate / true stride time). Augmentation, per cycle unless noted:
- period mismatch: the ratio estimate/true is log-normal (σ = `period_sd`, per sample), because
  online the period comes from a model and the estimator's own cadence tracking;
- constant angle offsets per joint (sensor zero, marker placement: the hip flexion of the
  Schreiber table carries a per-subject offset of ~11°, so its σ is the largest);
- amplitude scaling about the cycle mean (people differ in range of motion);
- measurement noise on angle and velocity (per sample).

Centred sub-models (`centre`, `fit_centre`): every cycle's angles are moved so that its mean is the
population's mean at its period (`net.centre_level`); the estimator does the same online with the
running cycle mean, so a constant offset of a joint never reaches the network. The offset
augmentation then stands for the error of that running mean (and for the first cycle, before one
is known, for the pilot's own offset).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from services.phase.net import EMA_TAUS, centre_level, features
from services.phase.playback import cycle_splines, stride_times
from shared.gaitdata import joint_present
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


def fit_centre(df: pd.DataFrame, joints: tuple[JointName, ...]) -> np.ndarray:
    """(joints, 2): least squares of each cycle's mean angle on log(stride time), per joint."""
    splines = [s for s in cycle_splines(df, joints) if s is not None]
    present = np.all([joint_present(df, j) for j in joints], axis=0)
    log_t = np.log(stride_times(df)[present])
    means = np.stack([spl.angle(np.linspace(0, 1, 100, endpoint=False)).mean(axis=0) for spl in splines])
    design = np.column_stack([np.ones_like(log_t), log_t])
    if len(np.unique(log_t.round(6))) < 2:  # one period only: a constant level
        return np.column_stack([means.mean(axis=0), np.zeros(len(joints))])
    coef, *_ = np.linalg.lstsq(design, means, rcond=None)
    return coef.T.copy()


def training_samples(df: pd.DataFrame, joints: tuple[JointName, ...], per_cycle: int,
                     rng: np.random.Generator, augment: Augment | None = None,
                     ema_taus: tuple[float, ...] = EMA_TAUS, centre: np.ndarray | None = None) -> Samples:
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
        level = mean if centre is None else centre_level(centre, periods[row])
        scale = 1.0 + aug.amplitude_sd * rng.standard_normal(len(joints))
        offset = np.array([aug.offset_sd_deg.get(j, 0.0) for j in joints]) * rng.standard_normal(len(joints))
        angle = level + (angle - mean) * scale + offset + aug.angle_noise_deg * rng.standard_normal(angle.shape)
        # EMAs are linear in the angle: the same scale and offset; the filter has removed most noise.
        ema = np.tile(level, n_taus) + (spl.ema(phase) - np.tile(mean, n_taus)) * np.tile(scale, n_taus)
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
