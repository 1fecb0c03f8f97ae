"""Embry et al. 2018 (IEEE DataPort, "InclineExperiment.mat"): walking at speeds x inclines.

Native format: a MATLAB v7.3 file (= HDF5, read with h5py). Layout:
    Gaitcycle/<subject>/<trial>/kinematics/jointangles/{left,right}/{hip,knee,ankle}/{x,y,z}
    Gaitcycle/<subject>/<trial>/cycles/{left,right}/time      (optional: time of each sample, s)
    Gaitcycle/<subject>/subjectdetails                        (a MATLAB cell {name; value} pairs)
Trials are named `s<int>x<frac>i<incline>` (`s0x8i0` = 0.8 m/s at 0 deg; `i10` = +10 deg, `in10` =
-10 deg); only level walking (incline 0) is imported. MATLAB stores a (samples x strides) matrix
column-major, so h5py sees (strides, samples): every row of a joint-angle dataset is one cycle, sampled
evenly from 0 to 100 % (150 samples in the published file), resampled here to 101. Axes: x = sagittal
(flexion +), y = frontal (abduction +? see FRONTAL_SIGN), z = transverse, as in the dataset's
documentation. Subject details: `Age`, `Gender` (M/F), `Height` (mm in the published file; cm and m
are recognised by magnitude), `Weight` (kg).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from shared.gaitdata.importers import Progress, absent, iterate, resample_cycle

TRIAL_RE = re.compile(r"^s(\d+)x(\d+)i(n?)(\d+)$")
LEGS = {"left": "L", "right": "R"}
FRONTAL_SIGN = 1.0  # y is abduction-positive in the documented layout; flip here if a release differs


def parse_trial(name: str) -> tuple[float, float] | None:
    """`s0x8i0` -> (0.8, 0.0), `s1x2in5` -> (1.2, -5.0); None for other names."""
    m = TRIAL_RE.match(name)
    if not m:
        return None
    speed = float(f"{m.group(1)}.{m.group(2)}")
    incline = float(m.group(4)) * (-1 if m.group(3) else 1)
    return speed, incline


def _matlab_value(f, obj) -> object:
    """A MATLAB v7.3 value: char arrays (uint16) -> str, numeric -> float, references followed."""
    import h5py

    if isinstance(obj, h5py.Reference):
        obj = f[obj]
    data = obj[()]
    cls = obj.attrs.get("MATLAB_class", b"")
    cls = cls.decode() if isinstance(cls, bytes) else str(cls)
    if cls == "char":
        return "".join(chr(int(c)) for c in np.ravel(data))
    arr = np.ravel(np.asarray(data, dtype=float))
    return float(arr[0]) if arr.size else float("nan")


def read_subject_details(f, group) -> dict[str, object]:
    """`subjectdetails`: a cell of names and values (either orientation), as object references."""
    if "subjectdetails" not in group:
        return {}
    refs = np.asarray(group["subjectdetails"][()])
    if refs.ndim != 2 or 2 not in refs.shape:
        return {}
    pairs = refs if refs.shape[1] == 2 else refs.T
    out = {}
    for name_ref, value_ref in pairs:
        name = _matlab_value(f, name_ref)
        out[str(name).strip().lower()] = _matlab_value(f, value_ref)
    return out


def _height_m(value: object) -> float:
    h = float(value) if value is not None else float("nan")
    if h > 300:
        return h / 1000.0  # mm
    if h > 3:
        return h / 100.0  # cm
    return h


def _curves(group, leg: str, joint: str, axis: str) -> np.ndarray | None:
    path = f"kinematics/jointangles/{leg}/{joint}/{axis}"
    if path not in group:
        return None
    data = np.asarray(group[path][()], dtype=float)
    return data[None, :] if data.ndim == 1 else data


def import_embry(path: str | Path, progress: Progress = None) -> pd.DataFrame:
    import h5py

    rows = []
    with h5py.File(path, "r") as f:
        if "Gaitcycle" not in f:
            raise ValueError(f"{path}: no Gaitcycle group (not the InclineExperiment layout)")
        root = f["Gaitcycle"]
        for subject in iterate(sorted(root.keys()), progress):
            group = root[subject]
            details = read_subject_details(f, group)
            sex = str(details.get("gender", "")).strip().upper()[:1] or None
            for trial in sorted(group.keys()):
                parsed = parse_trial(trial)
                if parsed is None or parsed[1] != 0.0:
                    continue
                speed, incline = parsed
                tgroup = group[trial]
                for leg_name, leg in LEGS.items():
                    hip, knee = _curves(tgroup, leg_name, "hip", "x"), _curves(tgroup, leg_name, "knee", "x")
                    abd = _curves(tgroup, leg_name, "hip", "y")
                    times = (np.asarray(tgroup[f"cycles/{leg_name}/time"][()], dtype=float)
                             if f"cycles/{leg_name}/time" in tgroup else None)
                    n = max((len(c) for c in (hip, knee, abd) if c is not None), default=0)
                    for i in range(n):
                        stride_time = float(np.ptp(times[i])) if times is not None and i < len(times) else np.nan
                        rows.append({
                            "dataset": "embry2018", "subject_id": subject,
                            "age_years": float(details.get("age", np.nan)), "sex": sex,
                            "height_m": _height_m(details.get("height", np.nan)),
                            "mass_kg": float(details.get("weight", np.nan)),
                            "speed_m_s": speed, "incline_deg": incline, "leg": leg, "stride_index": i,
                            "stride_time_s": stride_time,
                            "hip_flexion_deg": resample_cycle(hip[i]) if hip is not None else absent(),
                            "hip_abduction_deg": FRONTAL_SIGN * resample_cycle(abd[i]) if abd is not None else absent(),
                            "knee_flexion_deg": resample_cycle(knee[i]) if knee is not None else absent(),
                            "trial_id": f"{subject}/{trial}",
                        })
    if not rows:
        raise ValueError(f"{path}: no level-walking (incline 0) cycles found")
    df = pd.DataFrame(rows)
    df["stride_index"] = df.groupby(["subject_id", "leg"]).cumcount()  # unique over the subject's trials
    return df
