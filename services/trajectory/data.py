"""Training/evaluation rows for the key-point network, from standard stride tables.

One `Cycles` per joint type: the cycles that have the joint, their pilot inputs, curves (rad), key
points and subject keys. `with_anchors` multiplies each cycle into samples anchored at several
current phases (the anchor input is what lets one cycle teach many samples, and what lets the model
absorb a per-subject offset such as the ~11° of the schreiber2019 hip flexion).

Missing height/mass (140 moissenet2019 cycles of unmatched subjects): imputed, not dropped —
height = leg length x the median height/leg-length ratio of the table's complete rows (2.12 on
../shared/data, r = 0.91), mass = BMI x height². Rows where that is impossible are dropped and counted.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from services.trajectory.keypoints import extract_batch
from services.trajectory.net import FEATURES
from shared.gaitdata import joint_curves, person_groups
from shared.keys import JointName

PILOT_COLUMNS = ("age_years", "sex_male", "height_m", "mass_kg", "speed_m_s")
EVAL_PHASES = (0.0, 0.25, 0.5, 0.75)


@dataclass
class Cycles:
    joint: str
    pilot: np.ndarray  # (m, 5) PILOT_COLUMNS
    curves: np.ndarray  # (m, 101) rad
    keypoints: np.ndarray  # (m, 12, 2) rad
    groups: np.ndarray  # (m,) person key (person_keys): the GroupKFold groups
    period_s: np.ndarray  # (m,) stride time (NaN where unknown)
    rows: np.ndarray  # (m,) index into the table
    counts: dict[str, int]
    subjects: np.ndarray | None = None  # (m,) subject key "dataset/id", what the data and the plots name
    legs: np.ndarray | None = None  # (m,) "L" / "R" / "" (unknown)

    def __len__(self) -> int:
        return len(self.groups)

    def subset(self, mask: np.ndarray) -> Cycles:
        return Cycles(self.joint, self.pilot[mask], self.curves[mask], self.keypoints[mask], self.groups[mask],
                      self.period_s[mask], self.rows[mask], self.counts,
                      None if self.subjects is None else self.subjects[mask],
                      None if self.legs is None else self.legs[mask])

    @property
    def speed(self) -> np.ndarray:
        return self.pilot[:, PILOT_COLUMNS.index("speed_m_s")]


def impute_anthropometrics(df: pd.DataFrame) -> tuple[pd.DataFrame, int]:
    """Fill NaN height/mass from leg length and BMI (module docstring); returns (table, rows imputed)."""
    df = df.copy()
    missing = df["height_m"].isna() | df["mass_kg"].isna()
    if not missing.any() or "leg_length_m" not in df or "bmi_kg_m2" not in df:
        return df, 0
    complete = ~missing & df["leg_length_m"].notna()
    if not complete.any():
        return df, 0
    ratio = float((df.loc[complete, "height_m"] / df.loc[complete, "leg_length_m"]).median())
    height = df["leg_length_m"] * ratio
    df.loc[missing, "height_m"] = df.loc[missing, "height_m"].fillna(height[missing])
    mass = df["bmi_kg_m2"] * df["height_m"] ** 2
    df.loc[missing, "mass_kg"] = df.loc[missing, "mass_kg"].fillna(mass[missing])
    filled = missing & df["height_m"].notna() & df["mass_kg"].notna()
    return df, int(filled.sum())


def pilot_inputs(df: pd.DataFrame) -> np.ndarray:
    sex = (df["sex"].astype(str) == "M").astype(float).to_numpy()
    return np.column_stack([df["age_years"].to_numpy(float), sex, df["height_m"].to_numpy(float),
                            df["mass_kg"].to_numpy(float), df["speed_m_s"].to_numpy(float)])


def cycles(df: pd.DataFrame, joint: JointName) -> Cycles:
    """The usable cycles of `joint` in a stride table (group means excluded)."""
    df = df[~df["is_group_mean"]] if "is_group_mean" in df else df
    df, imputed = impute_anthropometrics(df.reset_index(drop=True))
    curves = np.radians(joint_curves(df, joint))
    present = np.isfinite(curves).all(axis=1)
    pilot = pilot_inputs(df)
    inputs_ok = np.isfinite(pilot).all(axis=1)
    use = present & inputs_ok
    kp, kept = extract_batch(curves[use], joint)
    rows = np.flatnonzero(use)[kept]
    counts = {"rows": len(df), "with_joint": int(present.sum()), "imputed_height_mass": imputed,
              "dropped_inputs": int((present & ~inputs_ok).sum()), "dropped_keypoints": int((~kept).sum()),
              "used": len(rows)}
    return Cycles(joint, pilot[rows], curves[rows], kp, person_groups(df)[rows],
                  df["stride_time_s"].to_numpy(float)[rows], rows, counts,
                  (df["dataset"].astype(str) + "/" + df["subject_id"].astype(str)).to_numpy()[rows],
                  df["leg"].fillna("").astype(str).to_numpy()[rows] if "leg" in df else None)


def anchor_angle(curves: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """The curves' angle at `phase` (per row), linear between the 101 samples."""
    x = np.asarray(phase, dtype=float) * (curves.shape[1] - 1)
    i = np.clip(np.floor(x).astype(int), 0, curves.shape[1] - 2)
    t = x - i
    r = np.arange(len(curves))
    return (1 - t) * curves[r, i] + t * curves[r, i + 1]


def with_anchors(c: Cycles, phases: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X (m*k, 7), key points (m*k, 12, 2), cycle index (m*k,) for anchor `phases` (m, k) per cycle."""
    phases = np.asarray(phases, dtype=float)
    m, k = phases.shape
    idx = np.repeat(np.arange(m), k)
    ph = phases.reshape(-1)
    X = np.column_stack([c.pilot[idx], ph, anchor_angle(c.curves[idx], ph)])
    assert X.shape[1] == len(FEATURES)
    return X, c.keypoints[idx], idx


def training_anchor_phases(m: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """k anchor phases per cycle, stratified over the cycle (one per 1/k slice, at a random sample)."""
    base = np.arange(k) / k
    jitter = rng.integers(0, max(1, 100 // k), size=(m, k)) / 100
    return np.clip(base + jitter, 0.0, 0.99)


def history_partners(c: Cycles) -> np.ndarray:
    """Per cycle, the cycle that stands in for the pilot's last one (the service measures that one
    live): the same subject of the same table, the same leg where both are known, the nearest speed,
    then the nearest in table order; never itself; -1 where the subject has no other cycle. The tables
    rarely hold consecutive strides, so this partner is a harder stand-in than the stride just walked
    (another trial, often another speed)."""
    subjects = c.subjects if c.subjects is not None else c.groups
    legs = c.legs if c.legs is not None else np.full(len(c), "")
    partner = np.full(len(c), -1)
    speed = c.speed
    for subject in np.unique(subjects):
        idx = np.flatnonzero(subjects == subject)
        if len(idx) < 2:
            continue
        other_leg = (legs[idx, None] != legs[None, idx]) & (legs[idx, None] != "") & (legs[None, idx] != "")
        cost = (other_leg * 1e9 + np.abs(speed[idx, None] - speed[None, idx]) * 1e6
                + np.abs(c.rows[idx, None] - c.rows[None, idx]))
        np.fill_diagonal(cost, np.inf)
        partner[idx] = idx[np.argmin(cost, axis=1)]
    return partner


def cycle_offsets(c: Cycles, population_mean: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(m,) each cycle's mean angle against `population_mean(speed)` (`generator.history_offset`)."""
    return c.curves[:, :-1].mean(axis=1) - population_mean(c.speed)


def history_offsets(c: Cycles, population_mean: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(m,) the partner's offset per cycle (`history_partners`), NaN where there is none."""
    partner = history_partners(c)
    offsets = cycle_offsets(c, population_mean)
    return np.where(partner >= 0, offsets[np.maximum(partner, 0)], np.nan)


def history_noise(c: Cycles, population_mean: Callable[[np.ndarray], np.ndarray]) -> float | None:
    """Variance (rad²) of a cycle's offset about its partner's: the noise of the last cycle's offset as
    an observation of this one's (anchor.py); None where no subject has two cycles."""
    diff = history_offsets(c, population_mean) - cycle_offsets(c, population_mean)
    diff = diff[np.isfinite(diff)]
    return float(np.mean(diff**2)) if len(diff) else None


def eval_anchor_phases(m: int) -> np.ndarray:
    return np.tile(np.asarray(EVAL_PHASES), (m, 1))
