"""`exo eval --cross-pipeline`: the same people's knee from another processing pipeline (issue 16).

The Rehazenter persons who are in both tables (`schreiber2019`: angles computed here from the
markers; `moissenet2019`: the dataset authors' own processing) have knee curves from two pipelines.
The knee-only phase sub-model and the knee trajectory model are trained on the `moissenet2019`
persons *not* in both, then scored on the shared persons twice: on their `moissenet2019` cycles
(unseen people, the training pipeline) and on their `schreiber2019` cycles (the same unseen people,
another pipeline). The difference is what a change of pipeline costs, persons held equal. The
pipelines' own difference is reported too: per person, the mean knee curve of one minus the other's
(constant offset and RMS), over all their cycles.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from shared.config import Config
from shared.gaitdata.table import joint_curves

TRAIN_PIPELINE, OTHER_PIPELINE = "moissenet2019", "schreiber2019"
JOINT = "knee_flexion"


def shared_persons(df: pd.DataFrame) -> list[str]:
    ids = [set(df.loc[df["dataset"] == name, "subject_id"]) for name in (TRAIN_PIPELINE, OTHER_PIPELINE)]
    return sorted(ids[0] & ids[1])


def pipeline_difference(df: pd.DataFrame, persons: list[str]) -> dict[str, Any]:
    """Per person: mean knee curve of the other pipeline minus the training one's (deg)."""
    offsets, rms = [], []
    for person in persons:
        mine = df[df["subject_id"] == person]
        a = joint_curves(mine[mine["dataset"] == TRAIN_PIPELINE], JOINT).mean(axis=0)
        b = joint_curves(mine[mine["dataset"] == OTHER_PIPELINE], JOINT).mean(axis=0)
        offsets.append(float(np.mean(b - a)))
        rms.append(float(np.sqrt(np.mean((b - a - np.mean(b - a)) ** 2))))
    return {"offset_deg_median": float(np.median(offsets)), "offset_deg_range": [min(offsets), max(offsets)],
            "shape_rms_deg_median": float(np.median(rms)), "per_person_offset_deg": dict(zip(persons, offsets,
                                                                                              strict=True))}


def _phase(train: pd.DataFrame, tests: dict[str, pd.DataFrame], cfg: Config, seed: int) -> dict[str, Any]:
    from services.phase.evaluate import rows_with, stream_rows, summarize
    from services.phase.net import KNEE_ONLY
    from services.phase.train import as_model_set, fit_sets

    models, _ = fit_sets(train, rows_with(train, KNEE_ONLY), seed)
    model_set = as_model_set({KNEE_ONLY: models[KNEE_ONLY]})
    out = {}
    for name, test in tests.items():
        rows = rows_with(test, KNEE_ONLY)
        s = summarize(stream_rows(model_set, cfg, test, KNEE_ONLY, rows, desc=f"phase on {name}"), test, rows)
        out[name] = {k: s[k] for k in ("n", "cycles", "rmse_pct", "p95_abs_pct", "valid_share")}
    return out


def _trajectory(train: pd.DataFrame, tests: dict[str, pd.DataFrame], cfg: Config, seed: int,
                anchor_gain: float) -> dict[str, Any]:
    from services.trajectory.data import cycles
    from services.trajectory.evaluate import score_joint
    from services.trajectory.generator import TrajectoryModel
    from services.trajectory.train import fit_joint

    jm, _, _ = fit_joint(cycles(train, JOINT), {}, seed, gain=anchor_gain)
    model = TrajectoryModel({JOINT: jm}, {JOINT: cfg.limits(JOINT)}, {})
    out = {}
    for name, test in tests.items():
        scores = score_joint(model, JOINT, cycles(test, JOINT))
        n = len(scores["errors"])
        out[name] = {"n": n, "rel_rmse_mean": float(np.mean(scores["errors"])),
                     "fallbacks_share": scores["fallbacks"] / n if n else None, "unsafe": int(scores["unsafe"])}
    return out


def cross_pipeline(df: pd.DataFrame, cfg: Config, sections, anchor_gain: float = 1.0, seed: int = 0) -> dict[str, Any]:
    persons = shared_persons(df)
    if not persons:
        return {"skipped": f"no person is in both {TRAIN_PIPELINE} and {OTHER_PIPELINE} among the tables given"}
    shared = df["subject_id"].isin(persons)
    train = df[(df["dataset"] == TRAIN_PIPELINE) & ~shared].reset_index(drop=True)
    tests = {"same_pipeline": df[(df["dataset"] == TRAIN_PIPELINE) & shared].reset_index(drop=True),
             "other_pipeline": df[(df["dataset"] == OTHER_PIPELINE) & shared].reset_index(drop=True)}
    out: dict[str, Any] = {
        "protocol": f"{JOINT}: trained on {TRAIN_PIPELINE} persons not in {OTHER_PIPELINE}, scored on the persons"
                    f" in both: same_pipeline = their {TRAIN_PIPELINE} cycles, other_pipeline = their"
                    f" {OTHER_PIPELINE} ones",
        "persons": persons, "train_persons": int(train["subject_id"].nunique()),
        "pipeline_difference": pipeline_difference(df, persons),
    }
    if "phase" in sections:
        out["phase_knee_only"] = _phase(train, tests, cfg, seed)
    if "trajectory" in sections:
        out["trajectory_knee"] = _trajectory(train, tests, cfg, seed, anchor_gain)
    return out
