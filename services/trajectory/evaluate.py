"""`exo eval` for the trajectory model (protocol of issue 4).

For every cycle and every current phase in {0, 0.25, 0.5, 0.75}, taking the true angle there as the
current position: generate the cycle (network -> anchor shift -> safety filter), score
relative RMSE = RMSE(predicted vs real, 101 samples) / (max - min of the real curve). The stride time
of the cycle is the period the safety filter checks velocity and acceleration against.

The last cycle's offset (`history_offset`, what the service measures from the joint states of the
cycle just walked) is taken from another cycle of the same person (`data.history_partners`); the
same protocol without it is `first_cycle` (the service's first cycles after a start).

Reported per joint: `n, rel_rmse_mean, rel_rmse_p95, rel_rmse_max, unsafe` (outputs that still break a
safety rule after filtering: must be 0), `fallbacks`, `repaired`, `first_cycle`; the unfiltered network
(`raw_network`, diagnostic: the cost of the safety limits), and the two baselines on the same rows:
the speed-matched population mean curve and a linear regression of the key points on the same inputs.

Honesty note: on the tables the shipped model was trained on, these numbers are in-sample (the same
persons, `shared.gaitdata.seen`: `subjects_seen_in_training`, a `note`, and `seen` / `unseen` figures
where both occur); the leave-subjects-out numbers are the training's GroupKFold out-of-fold metrics,
stored in the artifact and echoed here as `trajectory.<joint>.leave_subjects_out`, with the same folds
scored under ±10° offsets as `leave_subjects_out_shifted` (docs/trajectory.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from services.trajectory.data import Cycles, cycles, eval_anchor_phases, history_offsets, with_anchors
from services.trajectory.generator import TrajectoryModel
from services.trajectory.keypoints import KeypointError, reconstruct, relative_rmse_rows, sanitize_keypoints
from services.trajectory.safety import MARGIN, is_safe
from shared.config import Config
from shared.gaitdata.seen import seen_mask, seen_summary, split, trained_persons
from shared.gaitdata.shift import DomainShift
from shared.keys import JOINTS, JointName


def summary(errors: np.ndarray) -> dict[str, Any]:
    errors = np.asarray(errors, dtype=float)
    if len(errors) == 0:
        return {"n": 0}
    return {"n": len(errors), "rel_rmse_mean": float(errors.mean()),
            "rel_rmse_p95": float(np.percentile(errors, 95)), "rel_rmse_max": float(errors.max())}


MAX_ALIGN_PCT = 5  # the largest circular time shift `rel_rmse_mean_aligned` tries, in % of the cycle


def aligned_errors(predicted: np.ndarray, real: np.ndarray, max_shift: int = MAX_ALIGN_PCT,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the relative RMSE after the best circular time shift of the prediction within
    ±`max_shift` samples (1 sample = 1 % of the cycle; + = the prediction was late), and that shift:
    timing told apart from shape (issue 37). Curves have 101 samples, the last = the first."""
    if len(real) == 0:
        return np.empty(0), np.empty(0, dtype=int)
    shifts = np.arange(-max_shift, max_shift + 1)
    errors = np.stack([relative_rmse_rows(_closed(np.roll(predicted[:, :-1], -k, axis=1)), real) for k in shifts])
    best = np.argmin(errors, axis=0)
    return errors[best, np.arange(len(real))], shifts[best]


def _closed(curves: np.ndarray) -> np.ndarray:
    return np.hstack([curves, curves[:, :1]])


def _curves(keypoints: np.ndarray) -> np.ndarray:
    return reconstruct(keypoints) if len(keypoints) else np.empty((0, 101))


def _linear_curves(model: TrajectoryModel, joint: JointName, X: np.ndarray) -> np.ndarray:
    out = []
    for kp in model.predict_linear(joint, X):
        try:
            out.append(reconstruct(sanitize_keypoints(kp)))  # the baseline has no ordering guarantee
        except KeypointError:
            out.append(np.full(101, np.nan))
    return np.stack(out) if out else np.empty((0, 101))


def score_joint(model: TrajectoryModel, joint: JointName, c: Cycles, period_scale: float = 1.0,
                anchor_noise_deg: float = 0.0, history: bool = True) -> dict[str, Any]:
    """Per-sample errors and safety counts of `model` on the cycles `c` (eval anchors). `period_scale`:
    the period the generator is given / the true one; `anchor_noise_deg`: noise on the current angle;
    `history`: the last cycle's offset is known (`data.history_offsets`), as in the service after its
    first cycle; without it, a first cycle."""
    X, _, idx = with_anchors(c, eval_anchor_phases(len(c)))
    offset = (history_offsets(c, model.joints[joint].population.mean_angle)[idx] if history
              else np.full(len(idx), np.nan))
    if anchor_noise_deg > 0:
        X[:, 6] += np.radians(np.random.default_rng(0).normal(0.0, anchor_noise_deg, len(X)))
    real = c.curves[idx]
    period = np.where(np.isfinite(c.period_s[idx]), c.period_s[idx], np.nanmedian(c.period_s) if len(c) else 1.0)
    period = period * period_scale
    speed = c.speed[idx]
    raw = model.predict_raw(joint, X, offset)
    filtered, unsafe, fallbacks, repaired = [], 0, 0, 0
    for i, kp in enumerate(raw):
        anchor = (float(X[i, 5]), float(X[i, 6]))
        known = float(offset[i]) if np.isfinite(offset[i]) else None
        res = model.make_safe(joint, kp, float(speed[i]), float(period[i]), anchor, known)
        unsafe += not is_safe(res.keypoints, float(period[i]), model.safety.limits[joint], anchor)
        fallbacks += res.fallback
        repaired += res.repaired
        filtered.append(res.keypoints)
    predicted = _curves(np.asarray(filtered))
    err = relative_rmse_rows(predicted, real) if len(idx) else np.empty(0)
    aligned, shift = aligned_errors(predicted, real)
    lim = model.safety.limits[joint]
    reachable = np.clip(real, lim.position_min + MARGIN, lim.position_max - MARGIN)  # what the limits allow
    try:
        raw_err = relative_rmse_rows(_curves(raw), real)
    except KeypointError:
        raw_err = np.full(len(idx), np.nan)
    pop = np.stack([model.joints[joint].population.curve(v) for v in speed]) if len(idx) else np.empty((0, 101))
    return {
        "errors": err, "raw_errors": raw_err, "aligned_errors": aligned, "aligned_shift": shift,
        "within_limits_errors": relative_rmse_rows(predicted, reachable) if len(idx) else np.empty(0),
        "population_errors": relative_rmse_rows(pop, real) if len(idx) else np.empty(0),
        "linear_errors": relative_rmse_rows(_linear_curves(model, joint, X), real) if len(idx) else np.empty(0),
        "unsafe": unsafe, "fallbacks": fallbacks, "repaired": repaired,
        "groups": c.groups[idx], "subjects": c.subjects[idx] if c.subjects is not None else c.groups[idx],
        "speed": speed, "anchor_phase": X[:, 5], "cycle_index": idx,
        "predicted": predicted, "real": real,
    }


def timing_figures(scores: dict[str, Any]) -> dict[str, Any]:
    """Shape without timing (`rel_rmse_mean_aligned`, the shift's distribution) and the safety
    filter's share of repairs and fallbacks."""
    n = len(scores["errors"])
    if n == 0:
        return {}
    shift = scores["aligned_shift"]
    return {"rel_rmse_mean_aligned": float(np.mean(scores["aligned_errors"])),
            "aligned_shift_pct": {"mean": float(np.mean(shift)), "sd": float(np.std(shift)),
                                  "p5": float(np.percentile(shift, 5)), "p95": float(np.percentile(shift, 95)),
                                  "at_bound": float(np.mean(np.abs(shift) == MAX_ALIGN_PCT))},
            "repaired_share": scores["repaired"] / n, "fallbacks_share": scores["fallbacks"] / n}


def joint_report(scores: dict[str, Any]) -> dict[str, Any]:
    out = summary(scores["errors"])
    out.update(unsafe=int(scores["unsafe"]), fallbacks=int(scores["fallbacks"]), repaired=int(scores["repaired"]))
    out.update(timing_figures(scores))
    if out["n"]:
        out["rel_rmse_mean_within_limits"] = float(np.mean(scores["within_limits_errors"]))
    out["raw_network"] = summary(scores["raw_errors"][np.isfinite(scores["raw_errors"])])
    out["baseline_population_mean"] = summary(scores["population_errors"])
    out["baseline_linear"] = summary(scores["linear_errors"][np.isfinite(scores["linear_errors"])])
    if out["n"]:
        out["beats_baselines"] = bool(out["rel_rmse_mean"] < out["baseline_population_mean"]["rel_rmse_mean"]
                                      and out["rel_rmse_mean"] < out["baseline_linear"].get("rel_rmse_mean", np.inf))
    return out


def robustness(df: pd.DataFrame, model_dir: Path, cfg: Config, shifts: list[DomainShift]) -> dict[str, Any]:
    """Per shift and joint: the protocol above on the shifted table (`shared.gaitdata.shift`): the real
    curve, the current angle and the last cycle's offset are all in the shifted convention.
    `rel_rmse_mean_within_limits` scores against the real curve clipped to the joint's limits (a knee
    shifted −10° spends most of its stance beyond the −5° limit, where no safe trajectory can go);
    `first_cycle`: without the last cycle's offset."""
    model = TrajectoryModel.load(Path(model_dir) / cfg.models.trajectory, cfg)
    out: dict[str, Any] = {}
    for shift in shifts:
        shifted, entry = shift.apply(df), {}
        for joint in JOINTS:
            c = cycles(shifted, joint)
            if len(c) == 0 or joint not in model.joints:
                continue
            scores = score_joint(model, joint, c, shift.period_scale, shift.noise_deg)
            first = score_joint(model, joint, c, shift.period_scale, shift.noise_deg, history=False)
            n = len(scores["errors"])
            entry[joint] = {"n": n, "rel_rmse_mean": float(np.mean(scores["errors"])),
                            "rel_rmse_mean_within_limits": float(np.mean(scores["within_limits_errors"])),
                            "rel_rmse_mean_aligned": float(np.mean(scores["aligned_errors"])),
                            "fallbacks_share": scores["fallbacks"] / n, "repaired_share": scores["repaired"] / n,
                            "unsafe": int(scores["unsafe"]), "dropped_keypoints": c.counts["dropped_keypoints"],
                            "first_cycle": {"rel_rmse_mean": float(np.mean(first["errors"])),
                                            "fallbacks_share": first["fallbacks"] / n, "unsafe": int(first["unsafe"])}}
        out[shift.name] = entry
    return out


def evaluate(df: pd.DataFrame, model_dir: Path, cfg: Config, plots_dir: Path | None,
             data_paths: tuple[Path, ...] = ()) -> dict[str, Any]:
    model = TrajectoryModel.load(Path(model_dir) / cfg.models.trajectory, cfg)
    loso = model.meta.get("leave_subjects_out", {})
    trained = trained_persons(model.meta, data_paths)
    df = df[~df["is_group_mean"]].reset_index(drop=True) if "is_group_mean" in df else df.reset_index(drop=True)
    result: dict[str, Any] = {"protocol": "anchors at phases 0/0.25/0.5/0.75, true angle as current position"}
    for joint in JOINTS:
        c = cycles(df, joint)
        if len(c) == 0 or joint not in model.joints:
            result[joint] = {"n": 0, "unsafe": 0, "fallbacks": 0}
            continue
        scores = score_joint(model, joint, c)
        report = joint_report(scores)
        first = score_joint(model, joint, c, history=False)
        report["first_cycle"] = {**summary(first["errors"]), "fallbacks": int(first["fallbacks"]),
                                 "unsafe": int(first["unsafe"])}
        report["dropped_cycles"] = {k: v for k, v in c.counts.items() if k.startswith(("dropped", "imputed"))}
        evaluated = df.iloc[c.rows]
        cycle_seen = None if trained is None else seen_mask(evaluated, trained)
        report.update(seen_summary(evaluated, cycle_seen))
        sample_seen = None if cycle_seen is None else cycle_seen[scores["cycle_index"]]
        for part, mask in split(sample_seen).items():
            report[part] = summary(scores["errors"][mask])
        if joint in loso:
            report["leave_subjects_out"] = loso[joint]
        if joint in model.meta.get("leave_subjects_out_shifted", {}):
            report["leave_subjects_out_shifted"] = model.meta["leave_subjects_out_shifted"][joint]
        result[joint] = report
        if plots_dir is not None:
            from services.trajectory.plots import plot_joint

            plot_joint(scores, joint, Path(plots_dir))
    return result
