"""PNG plots of the period model: period vs speed with the 95 % band, predicted vs true, residuals by subject."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from services.period.gp import PeriodGP, PeriodPrediction, profile_features


def plot_period_report(rows: pd.DataFrame, pred: PeriodPrediction, out_dir: Path, model: PeriodGP,
                       title: str = "") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    true_s = rows["stride_time_s"].to_numpy(dtype=float)
    speed = rows["speed_m_s"].to_numpy(dtype=float)
    paths = [_period_vs_speed(rows, true_s, speed, out_dir / "period_vs_speed.png", model, title),
             _predicted_vs_true(true_s, pred, out_dir / "predicted_vs_true.png", title),
             _residuals_by_subject(rows, true_s, pred, out_dir / "residuals_by_subject.png", title)]
    return paths


def _period_vs_speed(rows, true_s, speed, path, model, title) -> Path:
    fig, ax = plt.subplots(figsize=(8, 5))
    ax.scatter(speed, true_s, s=6, c="0.5", alpha=0.5, label="observed cycles")
    grid = np.linspace(0.0, max(2.6, speed.max()), 200)
    for sex, color in (("F", "tab:red"), ("M", "tab:blue")):
        ref = rows[rows["sex"] == sex]
        if ref.empty:
            continue
        age, height, mass = (float(ref[c].median()) for c in ("age_years", "height_m", "mass_kg"))
        pred = model.predict_period(np.vstack([profile_features(age, sex, height, mass, v) for v in grid]))
        label = f"{sex}: {age:.0f} y, {height:.2f} m, {mass:.0f} kg"
        ax.plot(grid, pred.period_s, color=color, label=f"prior, median {label}")
        ax.fill_between(grid, pred.lower_s, pred.upper_s, color=color, alpha=0.15, label="95 % interval")
        ax.plot(grid, np.where(pred.extrapolated, pred.period_s, np.nan), ":", color="k", lw=2)
    ax.plot([], [], ":", color="k", lw=2, label="extrapolated (flagged, clamped)")
    ax.set(xlabel="walking speed (m/s)", ylabel="gait period (s)", title=title or "Gait period prior vs speed")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _predicted_vs_true(true_s, pred, path, title) -> Path:
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.errorbar(true_s, pred.period_s, yerr=[pred.period_s - pred.lower_s, pred.upper_s - pred.period_s],
                fmt=".", ms=3, alpha=0.3, elinewidth=0.5)
    lim = [0.6, max(true_s.max(), pred.period_s.max()) * 1.05]
    ax.plot(lim, lim, "k--", lw=1)
    ax.set(xlim=lim, ylim=lim, xlabel="true period (s)", ylabel="predicted period (s), 95 % interval",
           title=title or "Predicted vs true")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _residuals_by_subject(rows, true_s, pred, path, title) -> Path:
    rel = 100 * (pred.period_s - true_s) / true_s
    subjects = rows["subject_key"].to_numpy()
    order = sorted(set(subjects))
    fig, ax = plt.subplots(figsize=(max(8, 0.22 * len(order)), 4.5))
    ax.boxplot([rel[subjects == s] for s in order], showfliers=False)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(range(1, len(order) + 1), [s.split("/")[-1] for s in order], rotation=90, fontsize=6)
    ax.set(ylabel="prior error (% of true period)", title=title or "Residuals by subject")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
