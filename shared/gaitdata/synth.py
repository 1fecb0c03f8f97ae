"""Synthetic gait: a standard stride table that looks like the real ones, for tests and the simulator
when no real data is present. Every row is labelled `dataset="synthetic"`; never report accuracy on it.

Model (per joint, angle in degrees at phase φ ∈ [0, 1]):
    mean(φ; v)  = a0(v) + Σ_k a_k(v) cos 2πkφ + b_k(v) sin 2πkφ,   k = 1..6, each coefficient
                  quadratic in (v - 1 m/s), v clamped to the calibrated speed range;
    subject     = offset + (1 + scale) · (mean − a0) at phase φ − shift   (random per subject);
    stride      = subject curve + small random harmonics 1..3 + a small amplitude jitter.
The coefficients below were fitted by `fit_calibration` on ../shared/data at development time
(knee: schreiber2019 + moissenet2019, hips: schreiber2019); reproduce them with
`python -m shared.gaitdata.synth --calibrate ../shared/data/schreiber2019_strides.parquet
../shared/data/moissenet2019_knee_cycles.parquet`. Nothing here reads data at run time.
"""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Iterable, Sequence

import numpy as np
import pandas as pd

from shared.gaitdata.table import JOINT_COLUMN, N_SAMPLES
from shared.keys import JOINTS, JointName

HARMONICS = 6
SPEED_RANGE = (0.15, 2.4)  # m/s: the coefficients are not extrapolated beyond the calibrated speeds

# rows: constant, (v - 1), (v - 1)^2; columns: a0, a1..a6 (cos), b1..b6 (sin); degrees
SPEED_COEFFS: dict[JointName, tuple[tuple[float, ...], ...]] = {
    "hip_flexion": (
        (13.74, 18.81, -2.862, -0.2989, 0.006331, -0.1511, 0.1071, -3.625, -1.493, 1.692, -0.06058,
         0.3125, 0.08988),
        (2.217, 5.607, -3.303, -0.1, -0.2078, 0.149, -0.1375, -2.855, 2.066, 0.9463, 0.4255,
         -0.0621, 0.1063),
        (1.675, 1.166, 2.767, 0.3328, -0.02428, 0.02555, -0.004213, 2.233, -0.3432, -1.697, -0.1531,
         -0.1197, -0.1004),
    ),
    "hip_abduction": (
        (-0.6311, -0.852, -0.6734, 1.554, -0.1772, 0.2617, 0.04385, -4.536, 0.7123, -0.3978,
         -0.08663, 0.166, -0.01945),
        (-1.091, -0.4768, 0.8668, 0.4423, -0.05584, -0.2147, -0.01836, -1.221, -0.0314, -0.702,
         -0.06704, 0.03547, 0.02684),
        (1.574, -0.09577, 0.8752, 0.2062, 0.1171, 0.007239, -0.04658, 0.1907, 0.9826, 0.541, 0.2511,
         0.02925, 0.06908),
    ),
    "knee_flexion": (
        (15.05, -2.959, -13.59, -0.8692, -0.01007, -0.592, 0.07367, -18.81, 5.371, 5.436, 0.6068,
         0.7123, 0.3663),
        (6.849, -2.028, -4.027, 1.292, -0.9609, -0.4214, -0.05755, -2.87, 8.709, 0.4452, -0.6394,
         0.291, -0.003881),
        (-2.651, 2.915, 4.02, -2.002, -0.2955, 0.881, 0.1007, 4.584, -3.093, -2.435, 0.7732,
         -0.1536, -0.3847),
    ),
}
# T = a · v^b (s, v in m/s), log-normal residual sd; fitted on both tables' stride times
STRIDE_TIME = (1.227, -0.620, 0.087)
# subject random effects: offset sd (deg), amplitude scale sd (relative), phase shift sd (cycle fraction)
SUBJECT_SD: dict[JointName, tuple[float, float, float]] = {
    "hip_flexion": (5.0, 0.08, 0.010),
    "hip_abduction": (1.5, 0.15, 0.010),
    "knee_flexion": (3.0, 0.08, 0.010),
}
# stride-to-stride noise: sd (deg) of each cos/sin coefficient of harmonics 1..3, amplitude jitter sd
STRIDE_SD: dict[JointName, tuple[float, float]] = {
    "hip_flexion": (0.5, 0.03),
    "hip_abduction": (0.3, 0.05),
    "knee_flexion": (0.7, 0.03),
}


def _basis(phase: np.ndarray) -> np.ndarray:
    """(len(phase), 1 + 2K) Fourier design matrix: 1, cos 2πkφ (k=1..K), sin 2πkφ (k=1..K)."""
    k = np.arange(1, HARMONICS + 1)
    arg = 2 * np.pi * np.outer(phase, k)
    return np.column_stack([np.ones(len(phase)), np.cos(arg), np.sin(arg)])


PHASE = np.linspace(0.0, 1.0, N_SAMPLES)
_BASIS = _basis(PHASE)


def speed_features(speed: np.ndarray | float) -> np.ndarray:
    v = np.clip(np.asarray(speed, dtype=float), *SPEED_RANGE) - 1.0
    return np.stack([np.ones_like(v), v, v**2], axis=-1)


def mean_curve(joint: JointName, speed: float) -> np.ndarray:
    """The calibrated population-mean curve (101 samples, degrees) of `joint` at `speed`."""
    coeffs = speed_features(speed) @ np.asarray(SPEED_COEFFS[joint])
    return _BASIS @ coeffs


def stride_time(speed: np.ndarray | float) -> np.ndarray:
    a, b, _ = STRIDE_TIME
    return a * np.clip(np.asarray(speed, dtype=float), *SPEED_RANGE) ** b


def _shifted_basis(shift: float) -> np.ndarray:
    return _basis(PHASE - shift)


def _subjects(rng: np.random.Generator, n: int) -> list[dict]:
    out = []
    for i in range(n):
        sex = "F" if rng.random() < 0.5 else "M"
        height = float(np.clip(rng.normal(1.64 if sex == "F" else 1.77, 0.065), 1.50, 2.00))
        bmi = float(np.clip(rng.normal(23.5, 2.8), 18.5, 32.0))
        effects = {j: (rng.normal(0, sd[0]), rng.normal(0, sd[1]), rng.normal(0, sd[2]))
                   for j, sd in SUBJECT_SD.items()}
        out.append({"subject_id": f"synth{i:03d}", "age_years": float(rng.integers(20, 66)), "sex": sex,
                    "height_m": round(height, 3), "mass_kg": round(bmi * height**2, 1),
                    "cadence_factor": float(np.exp(rng.normal(0, 0.04))), "effects": effects})
    return out


def _stride_curve(joint: JointName, speed: float, effect: tuple[float, float, float],
                  rng: np.random.Generator) -> np.ndarray:
    offset, scale, shift = effect
    coeffs = speed_features(speed) @ np.asarray(SPEED_COEFFS[joint])
    noise_sd, jitter_sd = STRIDE_SD[joint]
    coeffs = coeffs.copy()
    coeffs[1:] *= (1 + scale) * (1 + rng.normal(0, jitter_sd))
    for k in range(1, 4):
        coeffs[k] += rng.normal(0, noise_sd)
        coeffs[HARMONICS + k] += rng.normal(0, noise_sd)
    coeffs[0] += offset
    return _shifted_basis(shift) @ coeffs


def synthesize(n_subjects: int = 8, speeds: Sequence[float] = (0.4, 0.8, 1.2), cycles_per_speed: int = 5,
               seed: int = 0, joints: Iterable[JointName] = JOINTS) -> pd.DataFrame:
    """A synthetic standard stride table, deterministic by `seed`.

    Each subject walks `cycles_per_speed` cycles at each of `speeds` (±2 % per cycle), legs alternating;
    joints not in `joints` are all-NaN (absent), as in a real source that lacks them.
    """
    if n_subjects < 1 or cycles_per_speed < 1 or not len(speeds):
        raise ValueError("need at least one subject, one speed and one cycle per speed")
    if any(not (0 < s <= 4.0) for s in speeds):
        raise ValueError(f"speeds must be walking speeds in (0, 4] m/s, got {tuple(speeds)}")
    joints = tuple(joints)
    unknown = [j for j in joints if j not in JOINT_COLUMN]
    if unknown:
        raise ValueError(f"unknown joints {unknown}")
    rng = np.random.default_rng(seed)
    absent = np.full(N_SAMPLES, np.nan)
    rows = []
    for subject in _subjects(rng, n_subjects):
        height_factor = np.sqrt(subject["height_m"] / 1.72)  # taller people take longer strides
        index = 0
        for nominal in speeds:
            for _ in range(cycles_per_speed):
                speed = float(nominal * (1 + rng.normal(0, 0.02)))
                period = float(stride_time(speed) * height_factor * subject["cadence_factor"]
                               * np.exp(rng.normal(0, 0.02)))
                row = {"dataset": "synthetic", **{k: subject[k] for k in
                                                  ("subject_id", "age_years", "sex", "height_m", "mass_kg")},
                       "speed_m_s": round(speed, 4), "incline_deg": 0.0, "leg": "RL"[index % 2],
                       "stride_index": index, "stride_time_s": round(period, 4)}
                for joint, column in JOINT_COLUMN.items():
                    row[column] = (_stride_curve(joint, speed, subject["effects"][joint], rng)
                                   if joint in joints else absent.copy())
                rows.append(row)
                index += 1
    return pd.DataFrame(rows)


# --- development-time calibration --------------------------------------------------------------------

def fit_calibration(df: pd.DataFrame, joint: JointName) -> np.ndarray:
    """(3, 1 + 2K) coefficients: least squares of each cycle's Fourier coefficients on speed features."""
    from shared.gaitdata.table import joint_curves, joint_present

    present = joint_present(df, joint)
    curves = joint_curves(df, joint)[present]
    cycle_coeffs = np.linalg.lstsq(_BASIS, curves.T, rcond=None)[0].T
    features = speed_features(df["speed_m_s"].to_numpy()[present])
    return np.linalg.lstsq(features, cycle_coeffs, rcond=None)[0]


def _main(argv: list[str] | None = None) -> None:
    from shared.gaitdata.table import load_tables

    parser = argparse.ArgumentParser(description="print the fitted synthetic-gait coefficients")
    parser.add_argument("--calibrate", nargs="+", required=True, help="standard stride tables")
    args = parser.parse_args(argv)
    df = load_tables(args.calibrate)
    df = df[~df["is_group_mean"]]
    for joint in JOINTS:
        coeffs = fit_calibration(df, joint)
        rows = [textwrap.fill(", ".join(f"{c:.4g}" for c in row), 100, initial_indent="        (",
                              subsequent_indent="         ") + ")," for row in coeffs]
        print(f'    "{joint}": (', *rows, "    ),", sep="\n")


if __name__ == "__main__":
    _main()
