"""`exo eval --robustness`: the phase and trajectory protocols re-run under domain shifts.

What another lab or the exoskeleton's encoders change (`shared.gaitdata.shift.standard_shifts`):
per-joint and all-joint constant offsets (±5°, ±10°), gains 0.9 / 1.1, 1° angle noise, a period
input 10 % off. On a small deterministic slice of the table (`sample_persons`), so that it takes
minutes, not the hour the full tables would. Each shift reports phase RMSE per sub-model and, per
joint, trajectory `rel_rmse_mean` (also against what the joint limits allow, and for a first cycle,
without the last cycle's offset), `fallbacks_share` and `unsafe`; `summary` gives the worst change
against the unshifted run over the ±10° offsets (the issue's targets: phase ≤ +0.5 pp, trajectory
mean ≤ +1 point, fallbacks ≤ 5 %, unsafe 0) and over every shift.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import pandas as pd

from shared.config import Config
from shared.gaitdata import person_groups
from shared.gaitdata.shift import DomainShift, sample_persons, standard_shifts

PARTS = ("phase", "trajectory")


def robustness(df: pd.DataFrame, model_dir: Path, cfg: Config, sections, persons: int, cycles_per_person: int,
               plots_dir: Path | None, shifts: list[DomainShift] | None = None) -> dict[str, Any]:
    shifts = shifts or standard_shifts()
    sub = sample_persons(df, persons, cycles_per_person)
    per_part = {name: importlib.import_module(f"services.{name}.evaluate").robustness(sub, model_dir, cfg, shifts)
                for name in PARTS if name in sections}
    by_shift = {s.name: {name: part[s.name] for name, part in per_part.items()} for s in shifts}
    out: dict[str, Any] = {
        "protocol": "phase and trajectory protocols on the shifted table; angle = gain x angle + offset (deg)",
        "persons": sorted(set(person_groups(sub))), "cycles": len(sub),
        "shifts": by_shift, "summary": summarize(by_shift, shifts),
    }
    if plots_dir is not None:
        from exo.robustness_plots import plot_robustness

        out["plots"] = [str(p) for p in plot_robustness(by_shift, Path(plots_dir))]
    return out


def _is_big_offset(shift: DomainShift) -> bool:
    return bool(shift.offset_deg) and max(abs(v) for v in shift.offset_deg.values()) >= 10.0


def summarize(by_shift: dict[str, dict[str, Any]], shifts: list[DomainShift]) -> dict[str, Any]:
    """Worst change against `none`: over the ±10° offsets and over every shift."""
    base = by_shift.get("none", {})
    out: dict[str, Any] = {}
    for label, chosen in (("offsets_10deg", [s for s in shifts if _is_big_offset(s)]),
                          ("all_shifts", [s for s in shifts if s.name != "none"])):
        worst: dict[str, Any] = {}
        for model, unshifted in base.get("phase", {}).items():
            deltas = [(by_shift[s.name]["phase"][model]["rmse_pct"] - unshifted["rmse_pct"], s.name)
                      for s in chosen if by_shift[s.name]["phase"].get(model, {}).get("rmse_pct") is not None
                      and unshifted["rmse_pct"] is not None]
            if deltas:
                d, name = max(deltas)
                worst[f"phase_{model}_delta_pp"] = {"value": d, "shift": name}
        for joint, unshifted in base.get("trajectory", {}).items():
            rows = [(by_shift[s.name]["trajectory"][joint], s.name) for s in chosen
                    if joint in by_shift[s.name].get("trajectory", {})]
            if rows:
                for field, suffix in (("rel_rmse_mean", ""), ("rel_rmse_mean_within_limits", "_within_limits")):
                    d, name = max((100 * (r[field] - unshifted[field]), n) for r, n in rows)
                    worst[f"trajectory_{joint}_delta_points{suffix}"] = {"value": d, "shift": name}
                d, name = max((100 * (r["first_cycle"]["rel_rmse_mean"] - unshifted["first_cycle"]["rel_rmse_mean"]), n)
                              for r, n in rows)
                worst[f"trajectory_{joint}_first_cycle_delta_points"] = {"value": d, "shift": name}
                f, name = max((r["fallbacks_share"], n) for r, n in rows)
                worst[f"trajectory_{joint}_fallbacks_share"] = {"value": f, "shift": name}
                worst[f"trajectory_{joint}_unsafe"] = sum(r["unsafe"] + r["first_cycle"]["unsafe"] for r, _ in rows)
        out[label] = worst
    return out
