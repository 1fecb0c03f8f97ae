"""`exo train period`: kernel search with leave-subjects-out GroupKFold, then the shipped model.

1. Rows: cycles with `stride_time_s` and complete inputs (counted drops: unknown height/mass).
   Cycles that repeat one measurement (same subject, speed and stride time: Moissenet's per-trial
   cadence gives both cycles of a trial the same value) enter the GP once.
2. Search, as in the baseline: ConstantKernel × {RBF, Matern ν=0.5/1.5/2.5, RationalQuadratic,
   DotProduct, ExpSineSquared} + WhiteKernel on log(period), ARD kernels also with a lower bound
   of 30 σ on the pilot features' length scales; each scored out-of-fold (RMSE over all cycles)
   with GroupKFold by person, each GP fitted on a seeded subsample of MAX_TRAIN_ROWS measurements;
   then the best one on the linear target, to measure the log-target choice.
3. The chosen configuration becomes a mixture of N_SUBSAMPLES GPs on different subsamples, scored
   out-of-fold again; its std is calibrated on those residuals (`std_scale`); it is
   refitted (same subsample size) and shipped with the out-of-fold metrics (prior and adapted) and
   the stride-to-stride noise for the Kalman filter.
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning
from sklearn.model_selection import GroupKFold
from tqdm import tqdm

from services.period.adapt import AdaptSettings
from services.period.evaluate import by_dataset, full_metrics, usable_rows
from services.period.gp import ARTIFACT_KIND, ARTIFACT_VERSION, Z95, PeriodPrediction, rescaled
from services.period.model import KERNEL_NAMES, PeriodRegressor, feature_matrix
from shared.artifact import save_artifact
from shared.config import Config
from shared.gaitdata import labs, load_tables, person_groups
from shared.log import get_logger

log = get_logger("period.train")
MAX_TRAIN_ROWS = 450  # GP rows per fit: cubic cost, and measured more accurate than all 937 (docs/period.md)
ARD_KERNELS = ("rbf", "matern05", "matern15", "matern25")
# The shipped model mixes this many GPs, each on its own subsample (one subsample is a lucky or unlucky
# draw: out-of-fold RMSE 0.111-0.124 s over five seeds; their mixture 0.114 s, docs/period.md).
N_SUBSAMPLES = 5
ATTRIBUTION = ("Schreiber & Moissenet 2019 Sci Data 6:111; Moissenet, Leboeuf & Armand 2019 Sci Rep 9:9510;"
               " Lencioni et al. 2019 Sci Data 6:309 (where its table is in `data`)")
REPORTED = ("rmse_s", "mape", "coverage95", "adapted_mape", "adapted_mape_distinct")


def training_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per measurement: duplicated (subject, speed, stride time) cycles are one trial's value."""
    return rows.drop_duplicates(["subject_key", "speed_m_s", "stride_time_s"]).reset_index(drop=True)


def stride_noise_log(rows: pd.DataFrame, prior: PeriodPrediction | None = None) -> float:
    """Pooled within-condition std of log stride time, or of its offset from `prior` when given (the
    pilot's deviation from the prior is what the Kalman filter tracks): the filter's r."""
    values = np.log(rows["stride_time_s"].to_numpy(dtype=float))
    if prior is not None:
        values = values - np.log(prior.period_s)
    groups = pd.Series(values).groupby(rows["speed_condition"].to_numpy())
    dev = groups.transform(lambda v: v - v.mean()).to_numpy()
    dof = len(values) - groups.ngroups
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


def _score(entry: dict[str, Any]) -> float:
    return float("inf") if entry["rmse_s"] is None else entry["rmse_s"]


def calibrate_std(rows: pd.DataFrame, oof: PeriodPrediction) -> float:
    """Factor on the log-std that puts 95 % of leave-subjects-out log residuals inside ±1.96 σ."""
    z = np.abs(np.log(rows["stride_time_s"].to_numpy(dtype=float)) - np.log(oof.period_s)) / oof.log_std
    return float(max(np.quantile(z, 0.95) / Z95, 1.0))


def cross_lab(model: PeriodRegressor, train_df: pd.DataFrame, rows: pd.DataFrame,
              settings: AdaptSettings) -> dict[str, Any]:
    """Per lab: `model` fitted on the other labs' measurements, scored on this lab's cycles (the figure
    for a lab the model never saw; `shared.gaitdata.labs`). Empty with fewer than two labs."""
    lab_train, lab_rows = labs(train_df), labs(rows)
    out: dict[str, Any] = {}
    if len(set(lab_rows)) < 2:
        return out
    for lab in sorted(set(lab_rows)):
        fit = train_df[lab_train != lab]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            fitted = clone(model).fit(feature_matrix(fit), fit["stride_time_s"].to_numpy(dtype=float))
        test = rows[lab_rows == lab].reset_index(drop=True)
        m = full_metrics(test, fitted.predict_period(feature_matrix(test)), settings)
        out[lab] = {"trained_on": sorted(str(v) for v in set(lab_train[lab_train != lab])),
                    **{k: v for k, v in m.items() if k != "by_speed"}}
    return out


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
    note("stride noise (search)", obs_std_log=round(settings.obs_std_log, 4))
    base = PeriodRegressor(min_period_s=cfg.period.min_s, max_period_s=cfg.period.max_s, random_state=seed,
                           max_train_rows=MAX_TRAIN_ROWS)
    configs = [{"kernel": name, "log_target": True, "pilot_length_scale_min": lmin}
               for name in KERNEL_NAMES for lmin in ((0.01, 30.0) if name in ARD_KERNELS else (0.01,))]
    n_search = len(configs)
    search: list[dict[str, Any]] = []
    preds: list[PeriodPrediction | None] = []
    fits = (n_search + 1 + (N_SUBSAMPLES > 1)) * n_splits
    with warnings.catch_warnings(), tqdm(total=fits, desc="period kernel search",
                                         file=sys.stderr, disable=bool(os.environ.get("EXO_NO_PROGRESS"))) as bar:
        warnings.simplefilter("ignore", ConvergenceWarning)
        for i, config in enumerate(configs):  # grows by one: the linear-target run of the best kernel
            t0 = time.time()
            try:
                pred = out_of_fold(clone(base).set_params(**config), train_df, rows, n_splits, bar)
                m = full_metrics(rows, pred, settings)
                entry = {**config, **{k: m[k] for k in REPORTED},
                         "fit_s": round(time.time() - t0, 1)}
            except (np.linalg.LinAlgError, ValueError) as exc:  # a kernel that cannot fit this data loses
                entry, pred = {**config, "rmse_s": None, "error": str(exc)[:200]}, None
            search.append(entry)
            preds.append(pred)
            note("candidate", **entry)
            if i == n_search - 1:
                best_log = min(search, key=_score)
                configs.append({**{k: best_log[k] for k in ("kernel", "pilot_length_scale_min")}, "log_target": False})
        best = int(np.argmin([_score(e) for e in search]))
        chosen, oof = configs[best], preds[best]
        note("selected", **chosen)
        if N_SUBSAMPLES > 1:  # the chosen kernel as a mixture of GPs on different subsamples
            chosen = {**chosen, "n_subsamples": N_SUBSAMPLES}
            oof = out_of_fold(clone(base).set_params(**chosen), train_df, rows, n_splits, bar)
            note("mixture", n_subsamples=N_SUBSAMPLES,
                 **{k: v for k, v in full_metrics(rows, oof, settings).items() if k in REPORTED})
    std_scale = calibrate_std(rows, oof) if chosen["log_target"] else 1.0
    oof = rescaled(oof, std_scale, cfg.period.min_s, cfg.period.max_s)
    settings = replace(settings, obs_std_log=stride_noise_log(rows, oof))
    note("stride noise around the prior", obs_std_log=round(settings.obs_std_log, 4))
    cv_metrics = full_metrics(rows, oof, settings)
    protocol = (f"GroupKFold({n_splits}) by person, fitted on <= {MAX_TRAIN_ROWS} of {len(train_df)} measurements,"
                f" scored out-of-fold over all {len(rows)} cycles")
    cv_metrics.update({"protocol": protocol, **chosen, "std_scale": std_scale})
    note("leave-subjects-out", std_scale=round(std_scale, 3),
         **{k: cv_metrics[k] for k in REPORTED})
    cv_by_dataset = {**by_dataset(rows, oof, settings), **by_dataset(rows, oof, settings, labs(rows))}
    for name, m in cv_by_dataset.items():
        note("leave-subjects-out by dataset or lab", part=name, n=m["n"], **{k: m[k] for k in REPORTED})
    labs_cross = cross_lab(clone(base).set_params(**chosen, std_scale=std_scale), train_df, rows, settings)
    for name, m in labs_cross.items():
        note("cross-lab", scored=name, trained_on=m["trained_on"], n=m["n"], **{k: m[k] for k in REPORTED})

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        final = clone(base).set_params(**chosen, std_scale=std_scale).fit(feature_matrix(train_df),
                                                            train_df["stride_time_s"].to_numpy(dtype=float))
    note("final fit", kernel=str(final.kernel_), n_train=final.n_train_)

    meta = {
        "command": "exo train period", "seed": seed,
        "data": [Path(p).name for p in paths], "cycles": len(rows), "measurements": len(train_df),
        "dropped": counts, "features": ["age_years", "sex(F=0,M=1)", "height_m", "mass_kg", "speed_m_s"],
        "feature_min": final.feature_min_.tolist(), "feature_max": final.feature_max_.tolist(),
        "kernel": str(final.kernel_), "log_target": final.log_target,
        "cv_metrics": {k: v for k, v in cv_metrics.items() if k != "by_speed"},
        "cv_by_speed": cv_metrics["by_speed"], "cv_by_dataset": cv_by_dataset, "cross_lab": labs_cross,
        "kernel_search": search,
        "training_groups": sorted(set(person_groups(train_df))),
        "attribution": ATTRIBUTION,
    }
    adapt = {k: getattr(settings, k) for k in ("process_std_log", "obs_std_log", "gate_sigma", "relock_after",
                                               "min_s", "max_s")}
    artifact = save_artifact(Path(out_dir) / cfg.models.period, ARTIFACT_KIND, ARTIFACT_VERSION,
                             {"gp": final.gp_.to_dict(), "adapt": adapt}, meta)

    from services.period.plots import plot_period_report

    plots = plot_period_report(rows, oof, report_dir, final.gp_)
    summary = {"artifact": str(artifact), "kernel": str(final.kernel_), "log_target": final.log_target,
               "cv": {k: cv_metrics[k] for k in ("n", *REPORTED)},
               "cv_by_dataset": {k: {f: m[f] for f in ("n", *REPORTED)} for k, m in cv_by_dataset.items()},
               "cross_lab": {k: {f: m[f] for f in ("n", "trained_on", *REPORTED)} for k, m in labs_cross.items()},
               "kernel_search": search, "report": str(report_dir), "elapsed_s": round(time.time() - started, 1)}
    (report_dir / "report.json").write_text(json.dumps({**summary, "meta": meta, "cv_full": cv_metrics,
                                                        "plots": [str(p) for p in plots]}, indent=2, default=str))
    note("done", artifact=str(artifact), elapsed_s=summary["elapsed_s"])
    (report_dir / "run_log.jsonl").write_text("\n".join(run_log) + "\n")
    return summary
