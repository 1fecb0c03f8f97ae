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


def _curve_or_absent(value: object) -> np.ndarray:
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return np.full(N_SAMPLES, np.nan)
    return np.asarray(value, dtype=float)


def write_table(df: pd.DataFrame, path: str | os.PathLike[str], validate: bool = True) -> Path:
    """Write a standard stride table to parquet (curves as list<float64>, absent joints all-NaN).

    With `validate` (default) the table is checked strictly first: a bad table raises
    `TableValidationError` naming the rows and columns, and nothing is written.
    """
    from shared.gaitdata.validate import validate_table

    if validate:
        validate_table(df, strict=True)
    out = df.drop(columns=[c for c in ("subject_key",) if c in df.columns])
    if "is_group_mean" in out.columns and not out["is_group_mean"].fillna(False).astype(bool).any():
        out = out.drop(columns=["is_group_mean"])  # load_tables adds it back as False
    out = out.reset_index(drop=True)
    for column in CURVE_COLUMNS:
        out[column] = [_curve_or_absent(v) for v in out[column].to_numpy()]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    out.to_parquet(tmp, index=False)
    tmp.replace(path)  # never leave a half-written table behind
    return path


def summarize_table(df: pd.DataFrame) -> dict:
    """What a table holds: cycles, subjects per dataset, speeds, joints present, synthetic or not."""
    speeds = pd.to_numeric(df["speed_m_s"], errors="coerce")
    present = {joint: int(joint_present(df, joint).sum()) for joint in JOINT_COLUMN}
    subject_key = df["dataset"].astype(str) + "/" + df["subject_id"].astype(str)
    return {
        "cycles": len(df),
        "subjects": int(subject_key.nunique()),
        "datasets": {str(k): {"cycles": len(g), "subjects": int(g["subject_id"].nunique())}
                     for k, g in df.groupby("dataset", sort=True)},
        "speed_m_s": {"min": float(speeds.min()), "median": float(speeds.median()), "max": float(speeds.max())},
        "speed_classes_m_s": {f"{lo:.1f}-{lo + 0.4:.1f}": int(n) for lo, n in
                              speeds.groupby((speeds // 0.4) * 0.4).size().items()},
        "joints_present": present,
        "stride_time_known": int(pd.to_numeric(df["stride_time_s"], errors="coerce").notna().sum()),
        "synthetic": bool((df["dataset"] == "synthetic").any()),
    }


# schreiber2019 and moissenet2019 are one Rehazenter cohort: the same participant id is the same person
# in both tables (12 of 13 schreiber ids recur with the same sex; ages may differ by a session's year).
SAME_COHORT = ("schreiber2019", "moissenet2019")


def person_groups(df: pd.DataFrame) -> np.ndarray:
    """The unit of every leave-subjects-out split: one person, across the tables of one cohort.

    `subject_key` ("dataset/id") would put one person on both sides of a split. Ids are merged
    regardless of the recorded sex: when unsure, merging two people into one group only makes the
    split stricter, never leaky."""
    cohort = df["dataset"].isin(SAME_COHORT).to_numpy()
    return np.where(cohort, "rehazenter/" + df["subject_id"].astype(str), df["subject_key"].astype(str)).astype(str)


def labs(df: pd.DataFrame) -> np.ndarray:
    """The lab (measurement domain) of each row: `rehazenter` for the one cohort's tables, else the
    dataset. The unit of cross-lab figures (train on one lab, score on another)."""
    return np.array([g.split("/", 1)[0] for g in person_groups(df)], dtype=str)
