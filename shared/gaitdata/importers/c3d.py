"""C3D trials (Schreiber & Moissenet 2019, `../shared/data/raw/schreiber2019_c3d/<subject>/*.c3d`), via ezc3d.

From each walking trial (`<subject>_C<k>_<nn>.c3d`; static `_ST` trials are skipped) this reads:
- the `SUBJECT` parameter group: `LABELS` age, gender (0 = woman, 1 = man), weight (kg), height (m),
  leg lengths; `VALUES` in that order (looked up by label, not position);
- the foot-strike / foot-off events (`EVENT` LABELS `Foot Strike*` / `Foot Off`, CONTEXTS Left/Right,
  TIMES row 0 minutes, row 1 seconds): one cycle per pair of consecutive strikes of the same foot,
  stride time = their difference, toe-off % = the foot-off of that foot inside the cycle;
- walking speed = horizontal travel of the pelvis-marker centroid (L/R_IAS, L/R_IPS) over the cycle
  divided by the stride time.
Joint angles are NOT computed here (that needs a pelvis/hip-centre/knee model: the standard table's
curves come from the dataset's convert script), so the curve columns are all-NaN (absent); the rows
carry subject, speed and timing, which `check_against_table` compares with schreiber2019_strides.parquet.
"""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pandas as pd

from shared.gaitdata.importers import Progress, absent, iterate

TRIAL_RE = re.compile(r"^(?P<subject>\d+)_(?P<condition>C\d)_(?P<n>\d+)$")
PELVIS_MARKERS = ("L_IAS", "R_IAS", "L_IPS", "R_IPS")
CONTEXT_LEG = {"left": "L", "right": "R"}


def _param(params: dict, group: str, name: str) -> object:
    try:
        return params[group][name]["value"]
    except KeyError as err:
        raise ValueError(f"C3D parameter {group}:{name} missing") from err


def read_subject(params: dict) -> dict[str, float | str]:
    labels = [str(s).strip().lower() for s in _param(params, "SUBJECT", "LABELS")]
    values = np.asarray(_param(params, "SUBJECT", "VALUES"), dtype=float).ravel()
    subject = dict(zip(labels, values, strict=False))
    for key in ("age", "gender", "weight", "height"):
        if key not in subject:
            raise ValueError(f"SUBJECT parameter has no {key!r} (labels {labels})")
    return {"age_years": float(subject["age"]), "sex": "M" if subject["gender"] >= 0.5 else "F",
            "mass_kg": float(subject["weight"]), "height_m": float(subject["height"])}


def read_events(params: dict) -> pd.DataFrame:
    """Columns: leg (L/R), kind (strike/off), time_s; sorted by time."""
    labels = [str(s).strip().lower() for s in _param(params, "EVENT", "LABELS")]
    contexts = [str(s).strip().lower() for s in _param(params, "EVENT", "CONTEXTS")]
    times = np.asarray(_param(params, "EVENT", "TIMES"), dtype=float)
    seconds = times[0] * 60.0 + times[1]
    rows = []
    for label, context, t in zip(labels, contexts, seconds, strict=True):
        kind = "strike" if "strike" in label else "off" if "off" in label else None
        if kind and context in CONTEXT_LEG:
            rows.append({"leg": CONTEXT_LEG[context], "kind": kind, "time_s": float(t)})
    return pd.DataFrame(rows, columns=["leg", "kind", "time_s"]).sort_values("time_s", ignore_index=True)


def _pelvis_track(c3d) -> np.ndarray:
    """(frames, 2) horizontal centroid of the pelvis markers, metres (NaN where occluded)."""
    labels = [str(s) for s in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    unit = str(c3d["parameters"]["POINT"].get("UNITS", {}).get("value", ["mm"])[0]).strip().lower()
    scale = 0.001 if unit == "mm" else 1.0
    idx = [labels.index(m) for m in PELVIS_MARKERS if m in labels]
    if not idx:
        raise ValueError(f"no pelvis markers {PELVIS_MARKERS} in the trial")
    points = c3d["data"]["points"][:2, idx, :] * scale  # (xy, markers, frames)
    return np.nanmean(points, axis=1).T


def read_trial(path: Path) -> list[dict]:
    import ezc3d

    m = TRIAL_RE.match(path.stem)
    if not m:
        return []
    c3d = ezc3d.c3d(str(path))
    params = c3d["parameters"]
    subject = read_subject(params)
    events = read_events(params)
    rate = float(_param(params, "POINT", "RATE")[0])
    start = int(np.ravel(params.get("TRIAL", {}).get("ACTUAL_START_FIELD", {}).get("value", [1]))[0])
    track = _pelvis_track(c3d)
    rows = []
    for leg in ("R", "L"):
        strikes = events[(events.leg == leg) & (events.kind == "strike")]["time_s"].to_numpy()
        offs = events[(events.leg == leg) & (events.kind == "off")]["time_s"].to_numpy()
        for i, (t0, t1) in enumerate(itertools.pairwise(strikes)):
            f0, f1 = (round(t * rate) + 1 - start for t in (t0, t1))
            if not (0 <= f0 < f1 < len(track)):
                continue
            travel = float(np.linalg.norm(track[f1] - track[f0]))
            off = offs[(offs > t0) & (offs < t1)]
            rows.append({
                "dataset": "schreiber2019", "subject_id": m["subject"], **subject,
                "speed_m_s": travel / (t1 - t0), "incline_deg": 0.0, "leg": leg, "stride_index": i,
                "stride_time_s": round(t1 - t0, 4),
                "hip_flexion_deg": absent(), "hip_abduction_deg": absent(), "knee_flexion_deg": absent(),
                "trial_id": path.stem, "condition": m["condition"],
                "toe_off_pct": float(100 * (off[0] - t0) / (t1 - t0)) if off.size else np.nan,
                "foot_strike_s": t0,
            })
    return rows


def import_c3d(path: str | Path, progress: Progress = None) -> pd.DataFrame:
    """A C3D file or a folder of them (searched recursively)."""
    path = Path(path)
    files = [path] if path.is_file() else sorted(path.rglob("*.c3d"))
    files = [f for f in files if TRIAL_RE.match(f.stem)]
    if not files:
        raise FileNotFoundError(f"{path}: no walking-trial C3D files (<subject>_C<k>_<nn>.c3d)")
    rows = [row for f in iterate(files, progress) for row in read_trial(f)]
    if not rows:
        raise ValueError(f"{path}: no complete gait cycle (two foot strikes of one foot) in the C3D files")
    return pd.DataFrame(rows)


def check_against_table(imported: pd.DataFrame, table: pd.DataFrame, stride_tol_s: float = 0.011,
                        speed_tol: float = 0.05, toe_off_tol_pct: float = 2.0) -> list[str]:
    """Mismatches between C3D-derived rows and a standard table with `trial_id` (first cycle per leg)."""
    problems = []
    first = imported.sort_values("foot_strike_s").groupby(["trial_id", "leg"]).first()
    for _, row in table.iterrows():
        key = (row["trial_id"], row["leg"])
        if key not in first.index:
            problems.append(f"{key}: no cycle in the C3D files")
            continue
        c = first.loc[key]
        for column, tol in (("age_years", 1e-6), ("height_m", 1e-3), ("mass_kg", 1e-3)):
            if not abs(float(c[column]) - float(row[column])) <= tol * max(1.0, abs(float(row[column]))):
                problems.append(f"{key}: {column} C3D {c[column]} vs table {row[column]}")
        if c["sex"] != row["sex"]:
            problems.append(f"{key}: sex C3D {c['sex']} vs table {row['sex']}")
        if not abs(c["stride_time_s"] - row["stride_time_s"]) <= stride_tol_s:
            problems.append(f"{key}: stride_time_s C3D {c['stride_time_s']:.3f} vs table {row['stride_time_s']:.3f}")
        if not abs(c["speed_m_s"] - row["speed_m_s"]) <= speed_tol * row["speed_m_s"]:
            problems.append(f"{key}: speed_m_s C3D {c['speed_m_s']:.3f} vs table {row['speed_m_s']:.3f}")
        if "toe_off_pct" in row and not abs(c["toe_off_pct"] - row["toe_off_pct"]) <= toe_off_tol_pct:
            problems.append(f"{key}: toe_off_pct C3D {c['toe_off_pct']:.1f} vs table {row['toe_off_pct']:.1f}")
    return problems
