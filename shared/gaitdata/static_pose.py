"""Upright standing in the models' convention, measured: the static trials of the cohort the models
learnt from (Schreiber & Moissenet 2019, `raw/schreiber2019_c3d/<subject>/<subject>_ST.c3d`).

The stride table's angles were computed from the markers with an ISB pelvis frame, the Harrington hip
joint centre and Grood–Suntay joint coordinate systems (../shared/data/README.md). `joint_angles`
rebuilds that pipeline; `check_pipeline` shows it reproduces the table's curves on the walking trials
(bias < 0.1°, RMS < 0.5°), so the same code on the static trials gives the standing pose in the
models' own convention:

    .venv/bin/python -m shared.gaitdata.static_pose     # per person and leg, then mean and SD

Its output is the source of `shared.pose.REFERENCE_POSE_DEG` (docs/calibration.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

JOINTS = ("hip_flexion", "hip_abduction", "knee_flexion")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame(y: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """(frames, 3, 3) rotation with columns x, y, z: y along `y`, z as close to `z_hint` as orthogonality allows."""
    y = _unit(y)
    x = _unit(np.cross(y, z_hint))
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _flexion_adduction(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cardan Z-X-Y (flexion about the proximal segment's mediolateral axis first): angles in degrees."""
    return (np.degrees(np.arctan2(-r[..., 0, 1], r[..., 1, 1])),
            np.degrees(np.arcsin(np.clip(r[..., 2, 1], -1.0, 1.0))))


def markers(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """Every marker of a C3D file, (frames, 3) in the file's unit (mm here), and its parameters."""
    import ezc3d

    c3d = ezc3d.c3d(str(path))
    labels = [str(s) for s in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    points = c3d["data"]["points"][:3]
    return {label: points[:, i, :].T for i, label in enumerate(labels)}, c3d["parameters"]


def joint_angles(m: dict[str, np.ndarray], side: str) -> dict[str, np.ndarray]:
    """Hip flexion, hip abduction and knee flexion of one side ("R" / "L"), degrees per frame
    (+ = flexion / abduction for either leg). KeyError where a marker is missing."""
    lasis, rasis = m["L_IAS"], m["R_IAS"]
    mid_asis, mid_psis = (lasis + rasis) / 2, (m["L_IPS"] + m["R_IPS"]) / 2
    z = _unit(rasis - lasis)  # ISB pelvis: z to the right, x anterior in the ASIS-PSIS plane, y up
    x = _unit(mid_asis - mid_psis)
    x = _unit(x - np.sum(x * z, axis=-1, keepdims=True) * z)
    pelvis = np.stack([x, np.cross(z, x), z], axis=-1)
    width, depth = np.linalg.norm(rasis - lasis, axis=-1), np.linalg.norm(mid_asis - mid_psis, axis=-1)
    s = 1.0 if side == "R" else -1.0
    # Harrington et al. 2007, J Biomech 40:595, in mm in the pelvis frame.
    hjc_local = np.stack([-0.24 * depth - 9.9, -0.30 * width - 10.9, s * (0.33 * width + 7.3)], axis=-1)
    hjc = mid_asis + np.einsum("fij,fj->fi", pelvis, hjc_local)
    p = f"{side}_"
    knee, ankle = (m[p + "FLE"] + m[p + "FME"]) / 2, (m[p + "FAL"] + m[p + "TAM"]) / 2
    femur = _frame(hjc - knee, s * (m[p + "FLE"] - m[p + "FME"]))  # z to the right on both legs
    tibia = _frame(knee - ankle, s * (m[p + "FAL"] - m[p + "TAM"]))
    hip_flex, hip_add = _flexion_adduction(np.einsum("fji,fjk->fik", pelvis, femur))
    knee_ext, _ = _flexion_adduction(np.einsum("fji,fjk->fik", femur, tibia))
    return {"hip_flexion": hip_flex, "hip_abduction": -s * hip_add, "knee_flexion": -knee_ext}


def static_poses(raw_dir: str | Path) -> list[tuple[str, str, dict[str, float]]]:
    """(subject, side, angles) of every static trial under `raw_dir` (a side missing a marker is skipped)."""
    out = []
    for path in sorted(Path(raw_dir).glob("*/*_ST.c3d")):
        m, _params = markers(path)
        for side in ("R", "L"):
            try:
                angles = joint_angles(m, side)
            except KeyError:
                continue
            out.append((path.stem.removesuffix("_ST"), side, {j: float(np.nanmean(a)) for j, a in angles.items()}))
    return out


def summary(poses: list[tuple[str, str, dict[str, float]]]) -> dict[str, tuple[float, float]]:
    """Per joint (mean, SD) over people and legs, degrees."""
    values = {j: np.array([p[2][j] for p in poses]) for j in JOINTS}
    return {j: (float(v.mean()), float(v.std(ddof=1))) for j, v in values.items()}


def check_pipeline(raw_dir: str | Path, table_path: str | Path, trials: int | None = None) -> list[dict[str, float]]:
    """`joint_angles` against the stride table on the walking trials: per cycle and joint, mean
    difference (bias) and RMS about it, degrees (6 Hz low-pass, 101 samples per cycle as the table)."""
    import pandas as pd
    from scipy.signal import butter, filtfilt

    from shared.gaitdata.importers.c3d import _param, read_events

    table = pd.read_parquet(table_path)
    out = []
    for trial in sorted(set(table.trial_id))[:trials]:
        path = Path(raw_dir) / trial.split("_")[0] / f"{trial}.c3d"
        if not path.exists():
            continue
        m, params = markers(path)
        rate = float(_param(params, "POINT", "RATE")[0])
        start = int(np.ravel(params.get("TRIAL", {}).get("ACTUAL_START_FIELD", {}).get("value", [1]))[0])
        events = read_events(params)
        b, a = butter(2, 6.0 / (rate / 2))
        for _, row in table[table.trial_id == trial].iterrows():
            try:
                angles = joint_angles(m, row.leg)
            except KeyError:
                continue
            strikes = events[(events.leg == row.leg) & (events.kind == "strike")].time_s.to_numpy()
            f0, f1 = (round(t * rate) + 1 - start for t in strikes[row.stride_index:row.stride_index + 2])
            for joint, series in angles.items():
                good = np.isfinite(series)
                smooth = filtfilt(b, a, np.interp(np.arange(len(series)), np.flatnonzero(good), series[good]))
                cycle = np.interp(np.linspace(f0, f1, 101), np.arange(len(smooth)), smooth)
                diff = cycle - np.asarray(row[f"{joint}_deg"])
                out.append({"trial": trial, "leg": row.leg, "joint": joint, "bias": float(diff.mean()),
                            "rms": float(np.sqrt(np.mean((diff - diff.mean()) ** 2)))})
    return out


def main() -> None:
    from shared.config import load_config

    raw = load_config().data_dir / "raw" / "schreiber2019_c3d"
    poses = static_poses(raw)
    for subject, side, angles in poses:
        print(f"{subject} {side} " + " ".join(f"{j} {v:+6.2f}" for j, v in angles.items()))
    for joint, (mean, sd) in summary(poses).items():
        print(f"{joint}: mean {mean:+.2f} deg, SD {sd:.2f} deg (n = {len(poses)} legs)")


if __name__ == "__main__":
    main()
