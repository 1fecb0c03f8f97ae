"""`exo train period`: kernel search with leave-subjects-out GroupKFold, then the shipped model.

1. Rows: cycles with `stride_time_s` and complete inputs (counted drops: unknown height/mass).
   Cycles that repeat one measurement (same subject, speed and stride time: Moissenet's per-trial
   cadence gives both cycles of a trial the same value) enter the GP once.
2. Search, as in the baseline: ConstantKernel × {RBF, Matern ν=0.5/1.5/2.5, RationalQuadratic,
   DotProduct, ExpSineSquared} + WhiteKernel on log(period), each scored out-of-fold with GroupKFold
   by person; then the best kernel on the linear target, to measure the log-target choice.
3. The best configuration (lowest out-of-fold RMSE) is refitted on every row and shipped with its
   out-of-fold metrics (prior and adapted) and the stride-to-stride noise for the Kalman filter.
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning
from sklearn.model_selection import GroupKFold
from tqdm import tqdm

from services.period.adapt import AdaptSettings
from services.period.evaluate import (
    ARTIFACT_KIND,
    ARTIFACT_VERSION,
    full_metrics,
    person_groups,
    usable_rows,
)
from services.period.model import KERNEL_NAMES, PeriodPrediction, PeriodRegressor, feature_matrix
from shared.artifact import save_artifact
from shared.config import Config
from shared.gaitdata import load_tables
from shared.log import get_logger

log = get_logger("period.train")


def training_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per measurement: duplicated (subject, speed, stride time) cycles are one trial's value."""
    return rows.drop_duplicates(["subject_key", "speed_m_s", "stride_time_s"]).reset_index(drop=True)


def stride_noise_log(rows: pd.DataFrame) -> float:
    """Pooled within-condition std of log stride time (distinct measurements): the Kalman filter's r."""
    logs = np.log(rows["stride_time_s"].to_numpy(dtype=float))
    groups = pd.Series(logs).groupby(rows["speed_condition"].to_numpy())
    dev = groups.transform(lambda v: v - v.mean()).to_numpy()
    dof = len(logs) - groups.ngroups
    return float(np.sqrt((dev**2).sum() / dof)) if dof > 0 else AdaptSettings().obs_std_log


def out_of_fold(model: PeriodRegressor, train: pd.DataFrame, rows: pd.DataFrame, n_splits: int,
                bar: tqdm | None = None) -> PeriodPrediction:
    """Predictions for every row of `rows` from a model that never saw that row's person."""
    X, y, g = feature_matrix(train), train["stride_time_s"].to_numpy(dtype=float), person_groups(train)
    g_rows = person_groups(rows)
    parts: dict[str, np.ndarray] = {}
    fields = ("period_s", "std_s", "lower_s", "upper_s", "log_std", "extrapolated")
    for name in fields:
        parts[name] = np.zeros(len(rows), dtype=bool if name == "extrapolated" else float)
    for fit_idx, test_idx in GroupKFold(n_splits=n_splits).split(X, y, g):
        held_out = np.isin(g_rows, np.unique(g[test_idx]))
        fold = clone(model).fit(X[fit_idx], y[fit_idx])
        pred = fold.predict_period(feature_matrix(rows[held_out]))
        for name in fields:
            parts[name][held_out] = getattr(pred, name)
        if bar is not None:
            bar.update(1)
    return PeriodPrediction(**parts)


def train(paths: list[Path], out_dir: Path, report_dir: Path | None, cfg: Config, seed: int = 0) -> dict[str, Any]:
    np.random.seed(seed)
    started = time.time()
    report_dir = Path(report_dir) if report_dir else Path(out_dir) / "reports" / "period"
    report_dir.mkdir(parents=True, exist_ok=True)
    run_log: list[str] = []

    def note(event: str, **fields: Any) -> None:
        log.info(event, **fields)
        run_log.append(json.dumps({"t_s": round(time.time() - started, 2), "event": event, **fields}, default=str))

    df = load_tables(paths)
    rows, counts = usable_rows(df)
    train_df = training_rows(rows)
    n_groups = len(set(person_groups(train_df)))
    if n_groups < 2:
        raise ValueError(f"period training needs cycles of at least 2 subjects with stride times, got {n_groups}")
    n_splits = min(5, n_groups)
    note("data", files=[str(p) for p in paths], cycles=len(rows), measurements=len(train_df), persons=n_groups,
         dropped_no_stride_time=counts["no_stride_time"], dropped_missing_inputs=counts["missing_inputs"],
         repeated_measurements=len(rows) - len(train_df))

    settings = AdaptSettings(obs_std_log=stride_noise_log(train_df), min_s=cfg.period.min_s, max_s=cfg.period.max_s)
    note("stride noise", obs_std_log=round(settings.obs_std_log, 4))
    base = PeriodRegressor(min_period_s=cfg.period.min_s, max_period_s=cfg.period.max_s, random_state=seed)
    configs = [{"kernel": name, "log_target": True} for name in KERNEL_NAMES]
    search: list[dict[str, Any]] = []
    oof: dict[int, PeriodPrediction] = {}
    with warnings.catch_warnings(), tqdm(total=(len(configs) + 1) * n_splits, desc="period kernel search",
                                         file=sys.stderr, disable=bool(os.environ.get("EXO_NO_PROGRESS"))) as bar:
        warnings.simplefilter("ignore", ConvergenceWarning)
        for i, config in enumerate(configs):  # grows by one: the linear-target run of the best kernel
            t0 = time.time()
            try:
                oof[i] = out_of_fold(clone(base).set_params(**config), train_df, rows, n_splits, bar)
                m = full_metrics(rows, oof[i], settings)
                entry = {**config, **{k: m[k] for k in ("rmse_s", "mape", "coverage95", "adapted_mape")},
                         "fit_s": round(time.time() - t0, 1)}
            except (np.linalg.LinAlgError, ValueError) as exc:  # a kernel that cannot fit this data loses
                entry = {**config, "rmse_s": float("inf"), "error": str(exc)[:200]}
            search.append(entry)
            note("candidate", **entry)
            if i == len(KERNEL_NAMES) - 1:
                best_kernel = min(search, key=lambda e: e["rmse_s"])["kernel"]
                configs.append({"kernel": best_kernel, "log_target": False})
    best = int(np.argmin([e["rmse_s"] for e in search]))
    cv_metrics = full_metrics(rows, oof[best], settings)
    cv_metrics.update({"protocol": f"GroupKFold({n_splits}) by person, out-of-fold over all {len(rows)} cycles",
                       **configs[best]})
    note("selected", **configs[best], rmse_s=cv_metrics["rmse_s"], mape=cv_metrics["mape"])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        final = clone(base).set_params(**configs[best]).fit(feature_matrix(train_df),
                                                            train_df["stride_time_s"].to_numpy(dtype=float))
    note("final fit", kernel=str(final.kernel_), n_train=final.n_train_)

    meta = {
        "command": "exo train period", "seed": seed,
        "data": [Path(p).name for p in paths], "cycles": len(rows), "measurements": len(train_df),
        "dropped": counts, "features": ["age_years", "sex(F=0,M=1)", "height_m", "mass_kg", "speed_m_s"],
        "feature_min": final.feature_min_.tolist(), "feature_max": final.feature_max_.tolist(),
        "kernel": str(final.kernel_), "log_target": final.log_target,
        "cv_metrics": {k: v for k, v in cv_metrics.items() if k != "by_speed"},
        "cv_by_speed": cv_metrics["by_speed"], "kernel_search": search,
        "training_groups": sorted(set(person_groups(train_df))),
        "attribution": "Schreiber & Moissenet 2019 Sci Data 6:111; Moissenet, Leboeuf & Armand 2019 Sci Rep 9:9510",
    }
    adapt = {k: getattr(settings, k) for k in ("process_std_log", "obs_std_log", "gate_sigma", "relock_after",
                                               "min_s", "max_s")}
    artifact = save_artifact(Path(out_dir) / cfg.models.period, ARTIFACT_KIND, ARTIFACT_VERSION,
                             {"model": final, "adapt": adapt}, meta)

    from services.period.plots import plot_period_report

    plots = plot_period_report(rows, oof[best], report_dir, final, title="")
    summary = {"artifact": str(artifact), "kernel": str(final.kernel_), "log_target": final.log_target,
               "cv": {k: cv_metrics[k] for k in ("n", "rmse_s", "mape", "coverage95", "adapted_mape")},
               "kernel_search": search, "report": str(report_dir), "elapsed_s": round(time.time() - started, 1)}
    (report_dir / "report.json").write_text(json.dumps({**summary, "meta": meta, "cv_full": cv_metrics,
                                                        "plots": [str(p) for p in plots]}, indent=2, default=str))
    note("done", artifact=str(artifact), elapsed_s=summary["elapsed_s"])
    (report_dir / "run_log.jsonl").write_text("\n".join(run_log) + "\n")
    return summary
