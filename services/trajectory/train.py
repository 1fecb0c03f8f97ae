"""`exo train trajectory`: search, leave-subjects-out evaluation and the shipped artifact.

Per joint type, on the cycles that have it (knee: every table; hips: the tables that have them):
1. a small hyperparameter search around the baseline (3 x 64 LeakyReLU, He normal, Adam 1e-3, batch
   32, 150 epochs, no dropout), each candidate scored by GroupKFold over `subject_key` — nobody is in
   both training and test — on the evaluation protocol (evaluate.py) after the safety filter, which
   also picks the anchor gain;
2. the out-of-fold metrics of the chosen candidate and of both baselines, fitted on the same folds:
   the leave-subjects-out numbers of the model card;
3. the final fit on all cycles, saved to `<out>/trajectory.pt` with those metrics in its metadata.
Fixed seeds throughout; `--report DIR` adds the JSON, the run log and PNG plots.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.linear_model import LinearRegression
from sklearn.model_selection import GroupKFold
from tqdm.auto import tqdm

from services.trajectory.anchor import fit_covariance
from services.trajectory.data import Cycles, cycles, history_noise, training_anchor_phases, with_anchors
from services.trajectory.evaluate import joint_report, score_joint
from services.trajectory.generator import JointModel, TrajectoryModel, pack_joint, save_model
from services.trajectory.model import KeypointRegressor
from services.trajectory.net import FEATURES, decode_outputs
from services.trajectory.population import PopulationMean
from shared.config import Config, JointLimits
from shared.gaitdata import load_tables
from shared.gaitdata.shift import DomainShift
from shared.keys import JOINTS
from shared.log import get_logger

BASELINE_PARAMS: dict[str, Any] = {"hidden": (64, 64, 64), "lr": 1e-3, "batch_size": 32, "epochs": 150,
                                   "weight_decay": 0.0, "dropout": 0.0}
# {"epochs": 0} = the speed prior alone (+ anchor conditioning). Around the baseline; small on purpose
# (the whole search must fit the 2-core training budget).
# Out of fold, longer training hurt: the net learns the training subjects (age/height/mass identify
# them) more than the population, so the search leans towards short, decayed training (docs/trajectory.md).
SEARCH: dict[str, list[dict[str, Any]]] = {
    "small": [{"epochs": 0}, {}, {"epochs": 20, "weight_decay": 0.05},
              {"hidden": (32, 32), "weight_decay": 0.05, "dropout": 0.2}],
    "large": [{"epochs": 0}, {"epochs": 10, "weight_decay": 0.05}, {"epochs": 40, "weight_decay": 0.05}],
}
ANCHOR_GAINS = (0.0, 0.5, 1.0)
# A network, or a larger anchor gain, must beat the simpler choice by this much (out-of-fold rel. RMSE
# mean) to be chosen: smaller gaps are within what another seed or fold split moves (2026-12-18: hip
# flexion network 7.12 vs prior 7.15 %, knee gain 1 vs 0 8.21 vs 8.27 %). The prior is cached per
# speed on the control path and cannot learn the training persons; a smaller gain pulls a closed loop
# less towards its joints' lag (knee gain 1: the cycle mean rose 5° over 46 cycles of `exo up --sim`).
PRIOR_MARGIN = 0.002
ANCHORS_PER_CYCLE_TARGET = 6000  # samples per joint: anchors per cycle = this / cycles, in [4, 40]
N_SPLITS = 5
# Prior sd of a constant offset of the angle convention (another lab's marker model, an exoskeleton's
# joint zeros): what the training residuals cannot show. 5° covers ±10° at 2 sd; measured out of fold
# against 0° and 10° (docs/trajectory.md, "The last cycle's offset").
DOMAIN_OFFSET_SD_DEG = 5.0
# The chosen model is also scored out of fold on its held-out persons with each joint offset by these
# (fitted on the unshifted persons): `meta.leave_subjects_out_shifted`, the domain-shift figure that
# `exo eval --robustness` (the shipped model, in-sample) cannot give.
OOF_SHIFTS_DEG = (-10.0, 10.0)


class RunLog:
    """Logfmt events on stderr plus the same events kept for the report (`train.log`)."""

    def __init__(self) -> None:
        self.log = get_logger("trajectory-train")
        self.lines: list[str] = []

    def __call__(self, event: str, **fields: Any) -> None:
        self.log.info(event, **fields)
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
        self.lines.append(f"{stamp} {event} " + " ".join(f"{k}={v}" for k, v in fields.items()))


def anchors_per_cycle(n_cycles: int) -> int:
    return int(np.clip(ANCHORS_PER_CYCLE_TARGET // max(n_cycles, 1), 4, 40))


def fit_joint(c: Cycles, params: dict[str, Any], seed: int, gain: float = 1.0,
              eval_set: Cycles | None = None, verbose: bool = False) -> tuple[JointModel, KeypointRegressor, Any]:
    """Network, population mean and linear baseline fitted on the cycles `c`."""
    rng = np.random.default_rng(seed)
    X, y, _ = with_anchors(c, training_anchor_phases(len(c), anchors_per_cycle(len(c)), rng))
    val = None
    if eval_set is not None:
        Xv, yv, _ = with_anchors(eval_set, training_anchor_phases(len(eval_set), 4, rng))
        val = (Xv, yv)
    net = KeypointRegressor(**{**BASELINE_PARAMS, **params}, seed=seed, verbose=verbose).fit(X, y, eval_set=val)
    pop = PopulationMean().fit(c.speed, c.curves, c.keypoints, c.joint)
    linear = LinearRegression().fit(X, y.reshape(len(y), -1))
    # what the anchor conditioning corrects along: the residuals of the speed prior, not the net's own
    # in-sample ones (those have lost the per-person offset the net memorised: measured worse out of fold)
    cov = fit_covariance(prior_keypoints(net, X), y)
    jm = JointModel(net.export(), pop, linear.coef_.T, linear.intercept_, gain, cov,
                    history_noise=history_noise(c, pop.mean_angle),
                    domain_offset_var=float(np.radians(DOMAIN_OFFSET_SD_DEG) ** 2))
    return jm, net, linear


def prior_keypoints(net: KeypointRegressor, X: np.ndarray) -> np.ndarray:
    """The fitted net's speed prior alone (its key points for the speed, no network residual)."""
    prior = net._prior(X)
    return decode_outputs(np.zeros_like(prior), prior, net.angle_scale_)


def _concat(parts: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for k in parts[0]:
        v = [p[k] for p in parts]
        out[k] = sum(v) if np.isscalar(v[0]) else np.concatenate(v)
    return out


def cross_validate(c: Cycles, params: dict[str, Any], seed: int, limits: dict[str, JointLimits],
                   bar: tqdm) -> dict[float, dict[str, Any]]:
    """Out-of-fold scores (evaluation protocol) per anchor gain, folds = subjects held out."""
    n_splits = min(N_SPLITS, len(set(c.groups)))
    by_gain: dict[float, list[dict[str, Any]]] = {g: [] for g in ANCHOR_GAINS}
    for fold, (tr, te) in enumerate(GroupKFold(n_splits).split(c.pilot, groups=c.groups)):
        jm, _, _ = fit_joint(c.subset(tr), params, seed + fold)
        for g in ANCHOR_GAINS:
            jm.anchor_gain = g
            tm = TrajectoryModel({c.joint: jm}, limits, {})
            by_gain[g].append(score_joint(tm, c.joint, c.subset(te)))  # type: ignore[arg-type]
        bar.update(1)
    return {g: _concat(parts) for g, parts in by_gain.items()}


def shifted_out_of_fold(c: Cycles, shifted: dict[str, Cycles], params: dict[str, Any], gain: float, seed: int,
                        limits: dict[str, JointLimits], bar: tqdm) -> dict[str, dict[str, Any]]:
    """Per shift: the folds of `cross_validate` (same seeds), each fitted on its unshifted training
    persons and scored on its held-out persons in `shifted[name]`, with the last cycle's offset and as
    a first cycle (without it)."""
    n_splits = min(N_SPLITS, len(set(c.groups)))
    parts: dict[str, dict[bool, list[dict[str, Any]]]] = {name: {True: [], False: []} for name in shifted}
    for fold, (tr, te) in enumerate(GroupKFold(n_splits).split(c.pilot, groups=c.groups)):
        jm, _, _ = fit_joint(c.subset(tr), params, seed + fold, gain)
        tm = TrajectoryModel({c.joint: jm}, limits, {})
        for name, cs in shifted.items():
            held_out = cs.subset(np.isin(cs.groups, c.groups[te]))
            for history in (True, False):
                parts[name][history].append(score_joint(tm, c.joint, held_out, history=history))  # type: ignore[arg-type]
        bar.update(1)
    return {name: {**_shift_report(_concat(by[True])), "first_cycle": _shift_report(_concat(by[False]))}
            for name, by in parts.items()}


def _shift_report(scores: dict[str, Any]) -> dict[str, Any]:
    n = max(len(scores["errors"]), 1)
    return {"n": len(scores["errors"]), "rel_rmse_mean": _mean(scores),
            "rel_rmse_mean_within_limits": float(np.mean(scores["within_limits_errors"])),
            "fallbacks_share": scores["fallbacks"] / n, "unsafe": int(scores["unsafe"])}


def _mean(scores: dict[str, Any]) -> float:
    return float(np.mean(scores["errors"]))


def search_joint(c: Cycles, seed: int, limits: dict[str, JointLimits], log: RunLog,
                 bar: tqdm) -> tuple[dict[str, Any], float, dict[str, Any], list[dict[str, Any]]]:
    grid = SEARCH["small" if len(c) < 500 else "large"]
    results = []
    scored: list[tuple[float, dict[str, Any], float, dict[str, Any]]] = []
    for cand in grid:
        t0 = time.monotonic()
        by_gain = cross_validate(c, cand, seed, limits, bar)
        for g, scores in by_gain.items():
            results.append({"params": _jsonable(cand), "anchor_gain": g, "oof_rel_rmse_mean": _mean(scores)})
            scored.append((_mean(scores), cand, g, scores))
        log("candidate scored", joint=c.joint, params=_jsonable(cand),
            best_gain_mean=round(min(_mean(s) for s in by_gain.values()), 5), seconds=round(time.monotonic() - t0, 1))
    best = min(m for m, *_ in scored)
    # within PRIOR_MARGIN of the best: the speed prior alone before a network, then the smallest gain
    chosen = min((row for row in scored if row[0] < best + PRIOR_MARGIN),
                 key=lambda row: (row[1].get("epochs") != 0, row[2], row[0]))
    return chosen[1], chosen[2], chosen[3], results


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def train(paths: list[Path], out_dir: Path, report_dir: Path | None, cfg: Config, seed: int = 0) -> dict[str, Any]:
    log = RunLog()
    started = time.monotonic()
    df = load_tables(paths)
    df = df[~df["is_group_mean"]].reset_index(drop=True)
    limits = {j: cfg.limits(j) for j in JOINTS}
    data = {j: cycles(df, j) for j in JOINTS}
    data = {j: c for j, c in data.items() if len(c) >= 2 and len(set(c.groups)) >= 2}
    for j, c in data.items():
        log("data", joint=j, subjects=len(set(c.groups)), **c.counts)
    if not data:
        raise ValueError("no joint has cycles from at least two subjects: nothing to train")
    n_steps = sum((len(SEARCH["small" if len(c) < 500 else "large"]) + 1) * min(N_SPLITS, len(set(c.groups)))
                  for c in data.values())
    packed, loso, loso_shifted, chosen, searches, losses, oof_scores = {}, {}, {}, {}, {}, {}, {}
    with tqdm(total=n_steps + len(data), desc="trajectory: search + final fit", file=sys.stderr) as bar:
        for joint, c in data.items():
            params, gain, scores, results = search_joint(c, seed, limits, log, bar)
            loso[joint] = joint_report(scores)
            chosen[joint] = {"params": _jsonable({**BASELINE_PARAMS, **params}), "anchor_gain": gain,
                             "anchors_per_cycle": anchors_per_cycle(len(c))}
            searches[joint] = results
            oof_scores[joint] = scores
            log("chosen", joint=joint, **chosen[joint], oof_mean=round(loso[joint]["rel_rmse_mean"], 5))
            shifted = {"none": c, **{f"{o:+g}deg": cycles(DomainShift(f"{o:+g}", {joint: o}).apply(df), joint)
                                     for o in OOF_SHIFTS_DEG}}
            loso_shifted[joint] = shifted_out_of_fold(c, shifted, params, gain, seed, limits, bar)
            log("shifted out of fold", joint=joint,
                **{name: round(r["rel_rmse_mean"], 5) for name, r in loso_shifted[joint].items()})
            # loss curves: one held-out split of the chosen candidate (validation = unseen subjects)
            t0 = time.monotonic()
            jm, net, linear = fit_joint(c, params, seed, gain)
            packed[joint] = pack_joint(jm.net, jm.population, linear, gain, jm.anchor_cov,
                                       history_noise=jm.history_noise, domain_offset_var=jm.domain_offset_var)
            losses[joint] = {"train (final fit)": net.loss_curve_}
            log("final fit", joint=joint, seconds=round(time.monotonic() - t0, 1),
                samples=len(c) * anchors_per_cycle(len(c)))
            bar.update(1)
    if report_dir is not None:
        for joint, c in data.items():  # validation loss on held-out subjects, for the loss plot
            tr, te = next(GroupKFold(min(N_SPLITS, len(set(c.groups)))).split(c.pilot, groups=c.groups))
            params = {k: tuple(v) if isinstance(v, list) else v for k, v in chosen[joint]["params"].items()}
            _, net, _ = fit_joint(c.subset(tr), params, seed, eval_set=c.subset(te))
            losses[joint].update({"train (fold 1)": net.loss_curve_, "held-out subjects (fold 1)": net.val_loss_curve_})
    meta = {
        "trained_on": [str(p) for p in paths],
        "command": "exo train trajectory " + " ".join(f"--data {p}" for p in paths) + f" --seed {seed}",
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "seed": seed,
        "features": list(FEATURES),
        "subjects": sorted({g for c in data.values() for g in c.groups}),
        "cycles": {j: c.counts for j, c in data.items()},
        "chosen": chosen,
        "leave_subjects_out": loso,
        "leave_subjects_out_shifted": loso_shifted,
        "train_seconds": round(time.monotonic() - started, 1),
        "attribution": "Schreiber & Moissenet 2019 Sci Data 6:111; Moissenet, Leboeuf & Armand 2019 Sci Rep 9:9510",
    }
    path = save_model(out_dir / cfg.models.trajectory, packed, meta)
    log("saved", path=str(path), seconds=meta["train_seconds"])
    summary = {"artifact": str(path), "train_seconds": meta["train_seconds"], "chosen": chosen,
               "leave_subjects_out": loso}
    if report_dir is not None:
        _write_report(report_dir, summary, searches, losses, oof_scores, log)
    return summary


def _write_report(report_dir: Path, summary: dict[str, Any], searches: dict[str, Any], losses: dict[str, Any],
                  oof_scores: dict[str, Any], log: RunLog) -> None:
    from services.trajectory.plots import plot_joint, plot_losses

    report_dir.mkdir(parents=True, exist_ok=True)
    plots = [str(plot_losses(losses, report_dir))]
    for joint, scores in oof_scores.items():
        plots += [str(p) for p in plot_joint(scores, joint, report_dir, tag="_oof")]
    report = {**summary, "search": searches, "plots": plots,
              "loss_curves": {j: {k: [round(x, 6) for x in v] for k, v in c.items()} for j, c in losses.items()}}
    (report_dir / "trajectory_report.json").write_text(json.dumps(report, indent=2, default=str))
    (report_dir / "train.log").write_text("\n".join(log.lines) + "\n")

