"""`exo eval` section `phase`: the streaming estimator scored on replayed cycles.

Protocol (issue 5): each cycle's curves are splined (periodic), played at 100 Hz in time order with
velocities from its stride time (`playback.stride_times`: the fallback rule where it is missing)
through the same `StreamingPhaseEstimator` the service runs, three repetitions of the cycle in a
row; the third is scored against the true phase t / stride time (circular error). The estimator's
period input (`set_period`, what the period service publishes) is the cycle's stride time, i.e. an
adapted period service; `period_off_10pct` repeats the knee-only figure with that input 10 % too
long, which the estimator's own cadence tracking must absorb. Invalid outputs count as missing and
are reported (`valid_share`). Persons the shipped model was trained on are flagged as in every
section (`shared.gaitdata.seen`), with `seen` / `unseen` figures where both occur. The baseline GPR
is scored on the same third repetition, sample by sample (it has no filter), linear error as in the
thesis and circular.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from services.phase.estimator import StreamingPhaseEstimator
from services.phase.net import EMA_TAUS, JOINT_SETS, PhaseModelSet, circular_error, load_model_set
from services.phase.playback import CycleSplines, cycle_splines, play_cycle, stride_times
from shared.config import Config
from shared.gaitdata import joint_present
from shared.gaitdata.seen import seen_mask, seen_summary, split, trained_persons
from shared.gaitdata.shift import DomainShift
from shared.gaitdata.table import person_groups
from shared.keys import JointName

RATE_HZ = 100.0
REPETITIONS = 3


def stream_cycle(models: PhaseModelSet, cfg: Config, splines: CycleSplines, stride_time_s: float,
                 period_input_s: float | None = None, noise_deg: float = 0.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Play one cycle REPETITIONS times through a fresh estimator; arrays of the last repetition.
    `noise_deg`: white noise on every angle sample (seeded), as an encoder's would be."""
    est = StreamingPhaseEstimator(models, cfg)
    est.set_period(stride_time_s if period_input_s is None else period_input_s)
    t, truth, angle, velocity = play_cycle(splines, stride_time_s, RATE_HZ, REPETITIONS)
    if noise_deg > 0:
        angle = angle + np.random.default_rng(seed).normal(0.0, noise_deg, angle.shape)
    pos, vel = np.radians(angle), np.radians(velocity)
    start = round((REPETITIONS - 1) * stride_time_s * RATE_HZ)
    n = len(t)
    phase, valid, latency_ns = np.zeros(n), np.zeros(n, bool), np.zeros(n)
    joints = splines.joints
    for i in range(n):
        t_ns = int(t[i] * 1e9)
        sample = {j: (pos[i, k], vel[i, k], t_ns) for k, j in enumerate(joints)}
        t0 = time.perf_counter_ns()
        out = est.update(t_ns, sample)
        latency_ns[i] = time.perf_counter_ns() - t0
        phase[i], valid[i] = out.phase, out.valid
    s = slice(start, n)
    return {"truth": truth[s], "phase": phase[s], "valid": valid[s], "latency_ns": latency_ns,
            "error": np.where(valid[s], circular_error(phase[s], truth[s]), np.nan), "t": t[s] - t[start],
            "cycles": np.array([est.cycle]), "last_cycle_s": np.array([est.last_cycle_s or np.nan])}


def rows_with(df: pd.DataFrame, joints: tuple[JointName, ...]) -> np.ndarray:
    return np.flatnonzero(np.all([joint_present(df, j) for j in joints], axis=0))


def stream_rows(models: PhaseModelSet, cfg: Config, df: pd.DataFrame, joints: tuple[JointName, ...],
                rows: np.ndarray, period_scale: float = 1.0, desc: str = "",
                noise_deg: float = 0.0) -> list[dict[str, np.ndarray]]:
    sub = df.iloc[rows].reset_index(drop=True)
    splines = cycle_splines(sub, joints, models.select(joints).ema_taus if models.select(joints) else EMA_TAUS)
    periods = stride_times(sub, cfg.period.min_s, cfg.period.max_s)
    out = []
    for i, (spl, period) in enumerate(tqdm(list(zip(splines, periods, strict=True)), desc=desc or "+".join(joints),
                                           leave=False)):
        out.append(stream_cycle(models, cfg, spl, period, period * period_scale, noise_deg, seed=i))
    return out


SPEED_BANDS = (0.0, 0.5, 0.8, 1.1, 1.4, 3.0)
BIAS = ("bias_pct", "bias_sd_pct", "rmse_debiased_pct")
# Every figure a subset of the cycles reports (the robustness shifts, seen / unseen).
HEADLINE = ("n", "cycles", "rmse_pct", "max_abs_pct", "valid_share", *BIAS)


def cycle_means(results: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Each cycle's mean signed error (cycles; + = the estimate ahead), NaN where nothing was valid."""
    return np.array([np.nanmean(r["error"]) if np.isfinite(r["error"]).any() else np.nan for r in results])


def bias_figures(results: list[dict[str, np.ndarray]]) -> dict[str, float | None]:
    """The error told apart (issue 37): a lead or lag (`bias_pct`: the mean signed error; `bias_sd_pct`:
    the spread of the per-cycle means) and what remains once each cycle's own mean is removed
    (`rmse_debiased_pct`), all in % of the cycle."""
    means = cycle_means(results)
    ok = np.isfinite(means)
    if not ok.any():
        return {"bias_pct": None, "bias_sd_pct": None, "rmse_debiased_pct": None}
    errors = np.concatenate([r["error"] for r in results])
    rest = np.concatenate([r["error"] - m for r, m in zip(results, means, strict=True) if np.isfinite(m)])
    return {"bias_pct": float(100 * np.nanmean(errors)), "bias_sd_pct": float(100 * np.std(means[ok])),
            "rmse_debiased_pct": float(100 * np.sqrt(np.nanmean(rest**2)))}


def summarize(results: list[dict[str, np.ndarray]], df: pd.DataFrame | None = None,
              rows: np.ndarray | None = None) -> dict[str, Any]:
    errors = np.concatenate([r["error"] for r in results])
    valid = ~np.isnan(errors)
    latency_us = np.concatenate([r["latency_ns"] for r in results]) / 1e3
    summary = {
        "n": int(valid.sum()),
        "cycles": len(results),
        "rmse_pct": float(100 * np.sqrt(np.mean(errors[valid] ** 2))) if valid.any() else None,
        "max_abs_pct": float(100 * np.max(np.abs(errors[valid]))) if valid.any() else None,
        "p95_abs_pct": float(100 * np.percentile(np.abs(errors[valid]), 95)) if valid.any() else None,
        "valid_share": float(valid.mean()),
        **bias_figures(results),
        "latency_us_p50": float(np.percentile(latency_us, 50)),
        "latency_us_p99": float(np.percentile(latency_us, 99)),
    }
    if df is not None and rows is not None:
        sub = df.iloc[rows]
        per_cycle = np.array([np.sqrt(np.nanmean(r["error"] ** 2)) if np.isfinite(r["error"]).any() else np.nan
                              for r in results])
        speeds = sub["speed_m_s"].to_numpy(dtype=float)
        bands = {f"{lo:.1f}-{hi:.1f}": (speeds >= lo) & (speeds < hi) for lo, hi in itertools.pairwise(SPEED_BANDS)}
        bands = {band: mask for band, mask in bands.items() if mask.any()}
        summary["rmse_pct_by_speed"] = {band: float(100 * np.sqrt(np.nanmean(per_cycle[mask] ** 2)))
                                        for band, mask in bands.items()}
        summary["bias_by_speed"] = {band: bias_figures([r for r, m in zip(results, mask, strict=True) if m])
                                    for band, mask in bands.items()}
        summary["bias_pct_by_person"] = per_person_bias(results, person_groups(sub))
    return summary


def per_person_bias(results: list[dict[str, np.ndarray]], persons: np.ndarray) -> dict[str, float]:
    """Each person's mean signed error (% of the cycle) over their cycles."""
    means = cycle_means(results)
    return {person: float(100 * np.nanmean(means[persons == person]))
            for person in sorted(set(persons)) if np.isfinite(means[persons == person]).any()}


def baseline_errors(baseline: Any, results: list[dict[str, np.ndarray]],
                    splines: list[CycleSplines | None]) -> dict[str, Any]:
    """The baseline GPR on the samples of the scored repetitions (angle, velocity × period)."""
    xs, truth = [], []
    for r, spl in zip(results, splines, strict=True):
        xs.append(np.hstack([spl.angle(r["truth"]), spl.slope(r["truth"])]))
        truth.append(r["truth"])
    X, y = np.vstack(xs), np.concatenate(truth)
    estimate = baseline.predict(X)
    circ = circular_error(estimate, y)
    lat = []
    for i in range(min(200, len(X))):
        t0 = time.perf_counter_ns()
        baseline.predict(X[i:i + 1])
        lat.append((time.perf_counter_ns() - t0) / 1e3)
    return {"n": len(y), "rmse_pct": float(100 * np.sqrt(np.mean((estimate - y) ** 2))),
            "circular_rmse_pct": float(100 * np.sqrt(np.mean(circ**2))),
            "max_abs_pct": float(100 * np.max(np.abs(circ))), "latency_us_p99": float(np.percentile(lat, 99))}


def seen_parts(results: list[dict[str, np.ndarray]], seen: np.ndarray | None) -> dict[str, Any]:
    """`seen` / `unseen` headline figures (only where both occur)."""
    out = {}
    for part, mask in split(seen).items():
        s = summarize([r for r, m in zip(results, mask, strict=True) if m])
        out[part] = {k: s[k] for k in HEADLINE}
    return out


def robustness(df: pd.DataFrame, model_dir: Path, cfg: Config, shifts: list[DomainShift]) -> dict[str, Any]:
    """Per shift and sub-model: the streaming protocol on the shifted table (`shared.gaitdata.shift`)."""
    models, _ = load_model_set(Path(model_dir) / cfg.models.phase)
    out: dict[str, Any] = {}
    for shift in tqdm(shifts, desc="phase robustness", leave=False):
        shifted, entry = shift.apply(df), {}
        for joints in JOINT_SETS:
            rows = rows_with(shifted, joints)
            if models.select(joints) is None or models.select(joints).joints != joints or len(rows) == 0:
                continue
            s = summarize(stream_rows(models, cfg, shifted, joints, rows, shift.period_scale, shift.name,
                                      shift.noise_deg))
            entry["+".join(joints)] = {k: s[k] for k in (*HEADLINE[1:], "latency_us_p99")}
        out[shift.name] = entry
    return out


def fit_phase_offset(df: pd.DataFrame, models: PhaseModelSet, cfg: Config) -> dict[str, Any]:
    """The `phase_offset` that puts the published 0 % on the table's own gait events (docs/phase.md,
    the phase convention): the models' offset minus the mean signed error of the streaming protocol
    over every cycle of the table, with the richest joint set it covers. A fit, not a score: the
    caller never scores on these cycles (`exo eval --fit-offset`)."""
    for joints in JOINT_SETS:
        rows = rows_with(df, joints)
        if len(rows) and models.select(joints) is not None and models.select(joints).joints == joints:
            break
    else:
        raise ValueError("no cycle of the table has the joints of any phase sub-model")
    results = stream_rows(models, cfg, df, joints, rows, desc="fit phase offset")
    errors = np.concatenate([r["error"] for r in results])
    errors = errors[np.isfinite(errors)]
    if not len(errors):
        raise ValueError("the estimate was never valid on the table's cycles: nothing to fit an offset on")
    # The circular mean of the signed errors (each within ±0.5 cycle): a lead of +2 % gives -0.02.
    lead = float(np.arctan2(np.mean(np.sin(2 * np.pi * errors)), np.mean(np.cos(2 * np.pi * errors))) / (2 * np.pi))
    offset = (models.phase_offset - lead + 0.5) % 1.0 - 0.5
    return {"phase_offset": float(offset), "joint_set": "+".join(joints), "cycles": len(rows),
            "persons": len(np.unique(person_groups(df.iloc[rows]))), "bias_before_pct": 100 * lead,
            "offset_before": models.phase_offset}


def evaluate(df: pd.DataFrame, model_dir: Path, cfg: Config, plots_dir: Path | None,
             data_paths: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = Path(model_dir) / cfg.models.phase
    models, header = load_model_set(path)
    trained = trained_persons(header.get("meta", {}), data_paths)
    out: dict[str, Any] = {"model": str(path), "protocol": f"{REPETITIONS} repetitions at {RATE_HZ:.0f} Hz, "
                           "third scored, period input = stride time", "by_inputs": {}}
    plots: dict[str, tuple] = {}
    for joints in JOINT_SETS:
        if models.select(joints) is None or models.select(joints).joints != joints:
            continue
        rows = rows_with(df, joints)
        if len(rows) == 0:
            continue
        name = "+".join(joints)
        results = stream_rows(models, cfg, df, joints, rows)
        section = summarize(results, df, rows)
        sub = df.iloc[rows].reset_index(drop=True)
        seen = None if trained is None else seen_mask(sub, trained)
        section.update(seen_summary(sub, seen), **seen_parts(results, seen))
        baseline = models.baseline(name)
        if baseline is not None:
            section["baseline_gpr"] = baseline_errors(baseline, results, cycle_splines(sub, joints))
        if joints == ("knee_flexion",):
            off = summarize(stream_rows(models, cfg, df, joints, rows, 1.1, desc="period +10 %"))
            section["period_off_10pct"] = {"rmse_pct": off["rmse_pct"], "max_abs_pct": off["max_abs_pct"]}
        out["by_inputs"][name] = section
        plots[name] = (results, sub)
    if not out["by_inputs"]:  # e.g. a table of stride times only: nothing to score, the other sections go on
        out.update({"n": 0, "note": "no evaluation cycle has the joints of any phase sub-model"})
        return out
    # Headline figures: the richest joint set present in the data (the issue's `inputs`).
    head_name = next(iter(out["by_inputs"]))
    head = out["by_inputs"][head_name]
    out.update({"n": head["n"], "rmse_pct": head["rmse_pct"], "max_abs_pct": head["max_abs_pct"],
                **{k: head[k] for k in BIAS},
                "inputs": head_name.split("+"), "latency_us_p99": head["latency_us_p99"],
                "baseline_gpr": head.get("baseline_gpr"),
                "leave_subjects_out": header.get("meta", {}).get("cross_validation")})
    out.update({k: head[k] for k in ("subjects_seen_in_training", "persons", "persons_seen",
                                     "rows_seen_in_training", "note", "seen", "unseen") if k in head})
    if plots_dir is not None:
        from services.phase.plots import plot_streams

        plot_streams(plots, Path(plots_dir))
        out["plots"] = str(plots_dir)
    return out
