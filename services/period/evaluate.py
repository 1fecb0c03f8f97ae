"""`exo eval` section `period`: prior accuracy and calibration, and accuracy after online adaptation.

Protocol (issue 5): rows with a stride time and complete inputs; the prior is the model's median and
95 % interval; `adapted_mape` scores every cycle that has three preceding cycles of the same subject
and speed condition (cycles in their stored order), the Kalman filter having been fed the true stride
times of those three. Evaluated on the shipped model's own training data this leaks (the subjects
were seen); the honest leave-subjects-out figures are the training's out-of-fold metrics, reported
alongside as `leave_subjects_out` (see docs/period.md); persons seen in training are flagged as in every
section (`shared.gaitdata.seen`), with the prior's `seen` / `unseen` figures where both occur.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from services.period.adapt import AdaptSettings, adapted_estimate
from services.period.gp import PeriodPrediction, load_period_model
from services.period.model import feature_matrix
from shared.config import Config
from shared.gaitdata import labs
from shared.gaitdata.seen import seen_mask, seen_summary, split, trained_persons

ADAPT_OBSERVATIONS = 3
CONDITION_SPEED_JUMP = 0.15  # |Δ log speed| between consecutive cycles that starts a new speed condition


def usable_rows(df: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, int]]:
    """Rows with a stride time and every input, in stored order within each subject; with counts."""
    df = df[~df["is_group_mean"]] if "is_group_mean" in df else df
    has_time = np.isfinite(pd.to_numeric(df["stride_time_s"], errors="coerce").to_numpy(dtype=float))
    complete = np.isfinite(feature_matrix(df)).all(axis=1)
    counts = {"rows": len(df), "no_stride_time": int((~has_time).sum()),
              "missing_inputs": int((has_time & ~complete).sum())}
    out = df[has_time & complete].copy()
    out["_order"] = np.arange(len(out))
    out = out.sort_values(["subject_key", "stride_index", "_order"], kind="stable").reset_index(drop=True)
    out["speed_condition"] = speed_conditions(out)
    return out.drop(columns="_order"), counts


def speed_conditions(df: pd.DataFrame) -> np.ndarray:
    """Speed condition per row: the table's `condition` where given, else a new condition whenever the
    speed jumps by more than 15 % between consecutive cycles of a subject (Moissenet has none)."""
    labels = np.empty(len(df), dtype=object)
    prev_subject, prev_speed, index = None, np.nan, 0
    cond = df["condition"] if "condition" in df else pd.Series([None] * len(df), index=df.index)
    for i, (subject, speed, given) in enumerate(zip(df["subject_key"], df["speed_m_s"], cond, strict=True)):
        if isinstance(given, str) and given:
            labels[i] = f"{subject}/{given}"
            continue
        if subject != prev_subject or abs(np.log(speed / prev_speed)) > CONDITION_SPEED_JUMP:
            index = index + 1 if subject == prev_subject else 0
        prev_subject, prev_speed = subject, speed
        labels[i] = f"{subject}/speed{index}"
    return labels


def prior_metrics(true_s: np.ndarray, pred: PeriodPrediction) -> dict[str, Any]:
    err = pred.period_s - true_s
    inside = (true_s >= pred.lower_s) & (true_s <= pred.upper_s)
    return {
        "n": len(true_s),
        "rmse_s": float(np.sqrt(np.mean(err**2))),
        "mape": float(np.mean(np.abs(err) / true_s)),
        "max_abs_s": float(np.max(np.abs(err))),
        "coverage95": float(np.mean(inside)),
        "extrapolated": int(pred.extrapolated.sum()),
    }


def adapted_errors(rows: pd.DataFrame, pred: PeriodPrediction, settings: AdaptSettings,
                   n_observed: int = ADAPT_OBSERVATIONS) -> tuple[np.ndarray, np.ndarray]:
    """Relative error of the adapted period, for each row preceded by `n_observed` cycles of its
    condition; and whether that row's stride time is distinct from every observed one.

    Moissenet 2019 stores one cadence per trial, so both cycles of a trial carry the same stride time:
    a target that repeats an observed value is one measurement seen twice, and flatters a filter that
    follows its last input. The distinct rows give the figure for a pilot's next real stride."""
    true_s = rows["stride_time_s"].to_numpy(dtype=float)
    errors, distinct = [], []
    for _, idx in rows.groupby("speed_condition", sort=False).indices.items():
        idx = np.sort(idx)
        for k in range(n_observed, len(idx)):
            i = idx[k]
            observed = true_s[idx[k - n_observed:k]]
            estimate = adapted_estimate(float(pred.period_s[i]), float(pred.log_std[i]), observed.tolist(), settings)
            errors.append(abs(estimate - true_s[i]) / true_s[i])
            distinct.append(not np.any(observed == true_s[i]))
    return np.asarray(errors), np.asarray(distinct, dtype=bool)


def metrics_by_speed(true_s: np.ndarray, speed: np.ndarray, pred: PeriodPrediction) -> list[dict[str, Any]]:
    edges = [0.0, 0.4, 0.8, 1.2, 1.6, 10.0]
    out = []
    for lo, hi in itertools.pairwise(edges):
        m = (speed >= lo) & (speed < hi)
        if m.any():
            rel = np.abs(pred.period_s[m] - true_s[m]) / true_s[m]
            inside = (true_s[m] >= pred.lower_s[m]) & (true_s[m] <= pred.upper_s[m])
            out.append({"speed_m_s": [lo, hi], "n": int(m.sum()), "mape": float(rel.mean()),
                        "coverage95": float(inside.mean())})
    return out


def full_metrics(rows: pd.DataFrame, pred: PeriodPrediction, settings: AdaptSettings) -> dict[str, Any]:
    true_s = rows["stride_time_s"].to_numpy(dtype=float)
    out = prior_metrics(true_s, pred)
    adapted, distinct = adapted_errors(rows, pred, settings)
    out["adapted_n"] = len(adapted)
    out["adapted_mape"] = float(adapted.mean()) if len(adapted) else None
    out["adapted_n_distinct"] = int(distinct.sum())
    out["adapted_mape_distinct"] = float(adapted[distinct].mean()) if distinct.any() else None
    out["by_speed"] = metrics_by_speed(true_s, rows["speed_m_s"].to_numpy(dtype=float), pred)
    return out


def by_dataset(rows: pd.DataFrame, pred: PeriodPrediction, settings: AdaptSettings,
               names: np.ndarray | None = None) -> dict[str, Any]:
    """`full_metrics` per dataset of `rows`, or per label of `names` (only where there are two or more)."""
    names = rows["dataset"].astype(str).to_numpy() if names is None else np.asarray(names, dtype=str)
    if len(set(names)) < 2:
        return {}
    return {name: {k: v for k, v in full_metrics(rows[names == name].reset_index(drop=True),
                                                 pred.subset(names == name), settings).items() if k != "by_speed"}
            for name in sorted(set(names))}


def evaluate(df: pd.DataFrame, model_dir: Path, cfg: Config, plots_dir: Path | None,
             data_paths: tuple[Path, ...] = ()) -> dict[str, Any]:
    model, settings, header = load_period_model(Path(model_dir) / cfg.models.period)
    rows, counts = usable_rows(df)
    if rows.empty:
        return {"n": 0, "skipped": counts, "note": "no cycle with a stride time and complete inputs"}
    pred = model.predict_period(feature_matrix(rows))
    result = full_metrics(rows, pred, settings)
    meta = header.get("meta", {})
    trained = trained_persons(meta, data_paths)
    seen = None if trained is None else seen_mask(rows, trained)
    result.update({"skipped": counts, **seen_summary(rows, seen), "leave_subjects_out": meta.get("cv_metrics")})
    true_s = rows["stride_time_s"].to_numpy(dtype=float)
    for part, mask in split(seen).items():
        result[part] = prior_metrics(true_s[mask], pred.subset(mask))
    result["by_dataset"] = by_dataset(rows, pred, settings)
    result["by_lab"] = by_dataset(rows, pred, settings, labs(rows))
    if plots_dir is not None:
        from services.period.plots import plot_period_report

        plot_period_report(rows, pred, Path(plots_dir), model)
    return result
