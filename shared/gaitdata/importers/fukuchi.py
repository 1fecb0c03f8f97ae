"""Fukuchi et al. 2018 (PeerJ 6:e4640, "WBDS"): a public treadmill/overground walking dataset.

Native format (one folder): tab-separated `WBDSxxwalk{T01..T08,OS,OC,OF}ang.txt`, 101 rows (0-100 % of
the cycle; per-trial mean curves), columns `Time` then `{R,L}{Pelvis,Hip,Knee,Ankle,Foot}Angle{X,Y,Z}`
in degrees; subject metadata in `WBDSinfo.xlsx` (`Subject, FileName, AgeGroup, Age, Height` (cm),
`Mass, Gender, Dominance, LegLength, GaitSpeed(m/s)`). One standard row per file and leg.

Planes. Z is sagittal (a real file starts `RHipAngleZ` at 34.6 deg, `RKneeAngleZ` at 7.8 deg: hip and
knee flexion at heel strike), so hip/knee flexion = `{R,L}{Hip,Knee}AngleZ`. With Z the medio-lateral
flexion axis, ISB joint coordinate systems put ab/adduction about the anterior axis X and rotation about
the long axis Y - but this is checked on the data instead of assumed: `choose_frontal_axis` correlates
every X and Y hip curve with the normative abduction shape (adduction minimum in early stance, abduction
maximum in early swing) and takes the column and, per leg, the sign that match (ISB reports adduction
as positive, and software often mirrors the left side). The choice, its scores and the signs are
returned in `df.attrs["fukuchi"]` and the `abduction_source` column; a dataset where neither column
matches (|r| < MIN_TEMPLATE_CORRELATION), or both match about equally well (margin < MIN_MARGIN), is
refused rather than guessed.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from shared.gaitdata.importers import Progress, iterate, resample_cycle
from shared.gaitdata.synth import mean_curve

FILE_RE = re.compile(r"(WBDS\d+walk(?:T\d\d|O[SCF]))", re.IGNORECASE)
TRIAL_RE = re.compile(r"walk(T\d\d|O[SCF])", re.IGNORECASE)
LEGS = ("R", "L")
MIN_TEMPLATE_CORRELATION = 0.5
MIN_MARGIN = 0.1  # the chosen column must match clearly better than the other one
INFO_FILE = "WBDSinfo.xlsx"


def _trial_key(name: str) -> str | None:
    m = FILE_RE.search(name)
    return m.group(1).upper() if m else None


def read_info(path: Path) -> pd.DataFrame:
    info = pd.read_excel(path)
    need = ["Subject", "FileName", "Age", "Height", "Mass", "Gender", "GaitSpeed(m/s)"]
    missing = [c for c in need if c not in info.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}")
    info["trial_key"] = info["FileName"].astype(str).map(_trial_key)
    return info.dropna(subset=["trial_key"]).drop_duplicates("trial_key").set_index("trial_key")


def read_angles(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path, sep="\t")
    df.columns = [c.strip() for c in df.columns]
    if len(df) != 101:
        raise ValueError(f"{path}: {len(df)} rows, expected 101 (0-100 % of the cycle)")
    return df


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    denom = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / denom) if denom > 0 else 0.0


def choose_frontal_axis(trials: list[pd.DataFrame]) -> dict:
    """Which of HipAngleX / HipAngleY is ab/adduction, and its sign per leg (see module docstring)."""
    template = mean_curve("hip_abduction", 1.0)
    scores: dict[str, dict[str, float]] = {}
    for axis in ("X", "Y"):
        scores[axis] = {leg: float(np.mean([_corr(t[f"{leg}HipAngle{axis}"].to_numpy(float), template)
                                            for t in trials])) for leg in LEGS}
    strength = {a: float(np.mean([abs(v) for v in scores[a].values()])) for a in scores}
    axis, other = sorted(strength, key=strength.get, reverse=True)
    if (min(abs(v) for v in scores[axis].values()) < MIN_TEMPLATE_CORRELATION
            or strength[axis] - strength[other] < MIN_MARGIN):
        raise ValueError(f"cannot identify the frontal-plane hip column: template correlations {scores}")
    return {"axis": axis, "sign": {leg: 1.0 if scores[axis][leg] > 0 else -1.0 for leg in LEGS}, "scores": scores}


def _check_sagittal(trials: list[pd.DataFrame]) -> None:
    for joint, column in (("hip_flexion", "HipAngleZ"), ("knee_flexion", "KneeAngleZ")):
        template = mean_curve(joint, 1.0)
        r = np.mean([_corr(t[f"{leg}{column}"].to_numpy(float), template) for t in trials for leg in LEGS])
        if r < MIN_TEMPLATE_CORRELATION:
            raise ValueError(f"{column} does not look like {joint} (template correlation {r:.2f})")


def import_fukuchi(path: str | Path, progress: Progress = None) -> pd.DataFrame:
    folder = Path(path)
    files = sorted(p for p in folder.rglob("*ang.txt") if _trial_key(p.name))
    if not files:
        raise FileNotFoundError(f"{folder}: no WBDSxxwalk*ang.txt files")
    info_path = next(iter(folder.rglob(INFO_FILE)), None)
    if info_path is None:
        raise FileNotFoundError(f"{folder}: {INFO_FILE} not found")
    info = read_info(info_path)
    trials, keys = [], []
    for file in iterate(files, progress):
        trials.append(read_angles(file))
        keys.append(_trial_key(file.name))
    _check_sagittal(trials)
    frontal = choose_frontal_axis(trials)
    rows = []
    for key, angles in zip(keys, trials, strict=True):
        if key not in info.index:
            raise ValueError(f"{key}: no row in {INFO_FILE}")
        meta = info.loc[key]
        trial = TRIAL_RE.search(key).group(1).upper()
        for leg in LEGS:
            column = f"{leg}HipAngle{frontal['axis']}"
            sign = frontal["sign"][leg]
            rows.append({
                "dataset": "fukuchi2018", "subject_id": str(meta["Subject"]),
                "age_years": float(meta["Age"]), "sex": str(meta["Gender"]).strip().upper()[:1],
                "height_m": float(meta["Height"]) / 100.0, "mass_kg": float(meta["Mass"]),
                "speed_m_s": float(meta["GaitSpeed(m/s)"]), "incline_deg": 0.0, "leg": leg,
                "stride_index": 0, "stride_time_s": np.nan,
                "hip_flexion_deg": resample_cycle(angles[f"{leg}HipAngleZ"].to_numpy(float)),
                "hip_abduction_deg": sign * resample_cycle(angles[column].to_numpy(float)),
                "knee_flexion_deg": resample_cycle(angles[f"{leg}KneeAngleZ"].to_numpy(float)),
                "trial_id": key, "condition": trial, "abduction_source": ("-" if sign < 0 else "") + column,
            })
    df = pd.DataFrame(rows)
    df["stride_index"] = df.groupby(["subject_id", "leg"]).cumcount()
    df.attrs["fukuchi"] = frontal
    return df
