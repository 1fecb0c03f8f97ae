"""`exo train phase`: fit the phase sub-models (knee only; hip flexion + hip abduction + knee), score
them leave-subjects-out with the streaming protocol of `evaluate.py`, write `models/phase.pt`.

Folds: GroupKFold over persons. The Moissenet 2019 and Schreiber 2019 tables come from the same
Rehazenter cohort and share subject ids (all 13 Schreiber subjects are among the 43 Moissenet
ones), so the group is the subject id within that cohort, not `subject_key` (which would put one
person's knee cycles in training and their hip+knee cycles in the test fold). The knee-only model
of a fold is trained on every knee cycle of the fold's training persons, the hip+knee model on
their cycles that have all three joints; the hip+knee evaluation combines both (as the service
does), so its out-of-fold figure is honest too.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from sklearn.model_selection import GroupKFold
from tqdm import tqdm

from services.phase.baseline_gpr import BaselinePhaseGPR
from services.phase.evaluate import HEADLINE, baseline_errors, rows_with, stream_rows, summarize
from services.phase.model import PhaseRegressor, save_model_set
from services.phase.net import EMA_TAUS, HIP_KNEE, KNEE_ONLY, PhaseModelSet, PhaseNet
from services.phase.playback import cycle_splines
from services.phase.samples import Augment, fit_centre, training_samples
from shared.config import Config
from shared.gaitdata import load_tables, person_groups
from shared.keys import JointName

HYPERPARAMS = {"hidden": (64, 64), "epochs": 20, "lr": 3e-3, "batch_size": 512, "weight_decay": 1e-5}
SAMPLES_PER_CYCLE = {KNEE_ONLY: 100, HIP_KNEE: 400}  # ~190k and ~29k samples
N_SPLITS = 5
CENTRED = True  # sub-models on centred angles (offset-invariant online: net.PhaseNet, docs/phase.md)


def fit_sets(df: pd.DataFrame, rows: np.ndarray, seed: int) -> tuple[dict, dict]:
    """Sub-models and baseline GPRs fitted on `rows` of `df`, per joint set present there."""
    models: dict[tuple[JointName, ...], PhaseRegressor] = {}
    baselines: dict[tuple[JointName, ...], BaselinePhaseGPR] = {}
    for joints in (KNEE_ONLY, HIP_KNEE):
        sub_rows = np.intersect1d(rows, rows_with(df, joints))
        if len(sub_rows) == 0:
            continue
        sub = df.iloc[sub_rows].reset_index(drop=True)
        rng = np.random.default_rng(seed)
        centre = fit_centre(sub, joints) if CENTRED else None
        samples = training_samples(sub, joints, SAMPLES_PER_CYCLE[joints], rng, Augment(), centre=centre)
        models[joints] = PhaseRegressor(**HYPERPARAMS, random_state=seed).fit(samples.X, samples.phase)
        models[joints].centre_ = centre
        plain = training_samples(sub, joints, 20, rng, Augment(0.0, {}, 0.0, 0.0, 0.0))
        baselines[joints] = BaselinePhaseGPR(random_state=seed).fit(plain.X[:, : 2 * len(joints)], plain.phase)
    return models, baselines


def as_model_set(models: dict[tuple[JointName, ...], PhaseRegressor], baselines: dict | None = None) -> PhaseModelSet:
    nets = {j: PhaseNet(j, m.weights_, m.biases_, EMA_TAUS, getattr(m, "centre_", None)) for j, m in models.items()}
    return PhaseModelSet(nets, {"+".join(j): b for j, b in (baselines or {}).items()})


def cross_validate(df: pd.DataFrame, cfg: Config, seed: int) -> tuple[dict[str, Any], dict]:
    groups = person_groups(df)
    n_splits = min(N_SPLITS, len(np.unique(groups)))
    collected: dict[str, dict[str, list]] = {}
    folds = list(GroupKFold(n_splits=n_splits).split(df, groups=groups))
    for train_rows, test_rows in tqdm(folds, desc="phase GroupKFold", unit="fold"):
        models, baselines = fit_sets(df, train_rows, seed)
        model_set = as_model_set(models)
        for joints in (KNEE_ONLY, HIP_KNEE):
            rows = np.intersect1d(test_rows, rows_with(df, joints))
            if joints not in models or len(rows) == 0:
                continue
            results = stream_rows(model_set, cfg, df, joints, rows)
            name = "+".join(joints)
            acc = collected.setdefault(name, {"results": [], "rows": [], "baseline": [], "richest": []})
            acc["results"] += results
            if len(model_set.covering(joints)) > 1:  # the estimator combines sub-models: also without
                model_set.combine = False
                acc["richest"] += stream_rows(model_set, cfg, df, joints, rows, desc=f"{name} alone")
                model_set.combine = True
            acc["rows"].append(rows)
            splines = cycle_splines(df.iloc[rows].reset_index(drop=True), joints)
            acc["baseline"].append(baseline_errors(baselines[joints], results, splines))
    summary: dict[str, Any] = {"folds": n_splits, "groups": "person (subject id within the Rehazenter cohort)"}
    streams = {}
    for name, acc in collected.items():
        rows = np.concatenate(acc["rows"])
        section = summarize(acc["results"], df, rows)
        b = acc["baseline"]
        weights = np.array([x["n"] for x in b], float)
        section["baseline_gpr"] = {
            "rmse_pct": float(np.sqrt(np.average([x["rmse_pct"] ** 2 for x in b], weights=weights))),
            "circular_rmse_pct": float(np.sqrt(np.average([x["circular_rmse_pct"] ** 2 for x in b], weights=weights))),
            "max_abs_pct": float(max(x["max_abs_pct"] for x in b)),
            "latency_us_p99": float(np.median([x["latency_us_p99"] for x in b])),
        }
        if acc["richest"]:
            alone = summarize(acc["richest"])
            section["richest_sub_model_only"] = {k: alone[k] for k in HEADLINE}
        summary[name] = section
        streams[name] = (acc["results"], df.iloc[rows].reset_index(drop=True))
    return summary, streams


def train(paths: list[Path], out_dir: Path, report_dir: Path | None, cfg: Config, seed: int = 0) -> dict[str, Any]:
    torch.manual_seed(seed)
    np.random.seed(seed)
    started = time.time()
    df = load_tables(paths)
    df = df[~df["is_group_mean"]].reset_index(drop=True)
    cv, streams = cross_validate(df, cfg, seed)
    models, baselines = fit_sets(df, np.arange(len(df)), seed)
    meta = {
        "trained_on": [str(p) for p in paths],
        "cycles": {"+".join(j): len(rows_with(df, j)) for j in models},
        "subjects": int(df["subject_key"].nunique()),
        "persons": sorted(set(person_groups(df))),  # what `exo eval` calls seen in training
        "command": " ".join(["exo", *sys.argv[1:]]) if sys.argv and sys.argv[0].endswith("exo") else "exo train phase",
        "date": time.strftime("%Y-%m-%d"),
        "seed": seed,
        "hyperparameters": {**HYPERPARAMS, "ema_taus": list(EMA_TAUS), "centred": CENTRED,
                            "samples_per_cycle": {"+".join(k): v for k, v in SAMPLES_PER_CYCLE.items()}},
        "cross_validation": cv,
        "train_seconds": round(time.time() - started, 1),
    }
    path = save_model_set(out_dir / cfg.models.phase, models, meta, EMA_TAUS, baselines)
    summary = {"artifact": str(path), "cross_validation": cv, "train_seconds": meta["train_seconds"]}
    if report_dir is not None:
        from services.phase.plots import plot_streams

        report_dir.mkdir(parents=True, exist_ok=True)
        plot_streams(streams, report_dir, "(GroupKFold out-of-fold)")
        (report_dir / "phase_report.json").write_text(json.dumps({**meta, "artifact": str(path)}, indent=2))
        summary["report"] = str(report_dir)
    return summary
