"""The standard stride table (see ../shared/data/README.md): one row per gait cycle, 101-sample
joint curves in degrees (0, 1, ..., 100 % of the cycle), subject and speed columns."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from shared.keys import JointName

N_SAMPLES = 101
JOINT_COLUMN: dict[JointName, str] = {
    "hip_flexion": "hip_flexion_deg",
    "hip_abduction": "hip_abduction_deg",
    "knee_flexion": "knee_flexion_deg",
}
CURVE_COLUMNS = tuple(JOINT_COLUMN.values())
SUBJECT_COLUMNS = ("dataset", "subject_id", "age_years", "sex", "height_m", "mass_kg")
CYCLE_COLUMNS = ("speed_m_s", "incline_deg", "leg", "stride_index", "stride_time_s")
REQUIRED_COLUMNS = SUBJECT_COLUMNS + CYCLE_COLUMNS + CURVE_COLUMNS


def load_tables(paths: Iterable[str | os.PathLike[str]]) -> pd.DataFrame:
    """Concatenate standard stride tables; group-mean rows (`is_group_mean`) are kept but flagged.

    Adds `subject_key` = "dataset/subject_id", the unit for leave-subjects-out splits.
    """
    frames = []
    for path in paths:
        df = pd.read_parquet(path)
        missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"{path}: not a standard stride table, missing columns {missing}")
        frames.append(df)
    if not frames:
        raise ValueError("no stride table given")
    df = pd.concat(frames, ignore_index=True)
    if "is_group_mean" not in df.columns:
        df["is_group_mean"] = False
    df["is_group_mean"] = df["is_group_mean"].fillna(False).astype(bool)
    df["subject_key"] = df["dataset"].astype(str) + "/" + df["subject_id"].astype(str)
    return df


def joint_curves(df: pd.DataFrame, joint: JointName) -> np.ndarray:
    """(n_rows, 101) float array in degrees; rows where the joint is absent are all-NaN."""
    out = np.full((len(df), N_SAMPLES), np.nan)
    for i, value in enumerate(df[JOINT_COLUMN[joint]].to_numpy()):
        if value is not None:
            arr = np.asarray(value, dtype=float)
            if arr.shape == (N_SAMPLES,):
                out[i] = arr
    return out


def joint_present(df: pd.DataFrame, joint: JointName) -> np.ndarray:
    """Boolean mask: rows whose curve for `joint` is complete (101 finite samples)."""
    return np.isfinite(joint_curves(df, joint)).all(axis=1)


def standard_table_paths(data_dir: str | os.PathLike[str]) -> list[Path]:
    """The subject-level training tables in a data folder (group means excluded)."""
    return sorted(p for p in Path(data_dir).glob("*.parquet") if "group_means" not in p.name)
