"""PNG plots of `exo eval --robustness`: one bar chart per metric over the shifts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _bars(ax, names: list[str], series: dict[str, list[float]], ylabel: str) -> None:
    width = 0.8 / max(1, len(series))
    for k, (label, values) in enumerate(series.items()):
        ax.bar([i + k * width for i in range(len(names))], values, width, label=label)
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(names))], names, rotation=70, fontsize=7)
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)


def _get(entry: dict[str, Any], path: tuple[str, ...]) -> float:
    for key in path:
        entry = entry.get(key, {})
    return float(entry) if isinstance(entry, int | float) else 0.0


def plot_robustness(by_shift: dict[str, dict[str, Any]], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(by_shift)
    panels = []
    phase_models = sorted({m for v in by_shift.values() for m in v.get("phase", {})})
    if phase_models:
        panels.append(("phase RMSE (% of cycle)", {m: [by_shift[n]["phase"].get(m, {}).get("rmse_pct") or 0.0
                                                      for n in names] for m in phase_models}))
    joints = sorted({j for v in by_shift.values() for j in v.get("trajectory", {})})
    for path, label in ((("rel_rmse_mean",), "trajectory rel. RMSE mean (%)"),
                        (("first_cycle", "rel_rmse_mean"), "trajectory rel. RMSE mean, first cycle (%)"),
                        (("fallbacks_share",), "trajectory fallbacks (% of updates)")):
        if joints:
            panels.append((label, {j: [100.0 * _get(by_shift[n]["trajectory"].get(j, {}), path) for n in names]
                                   for j in joints}))
    if not panels:
        return []
    fig, axes = plt.subplots(len(panels), 1, figsize=(12, 3.2 * len(panels)), squeeze=False)
    for ax, (label, series) in zip(axes[:, 0], panels, strict=True):
        _bars(ax, names, series, label)
    fig.suptitle("exo eval --robustness: domain shifts")
    fig.tight_layout()
    path = out_dir / "robustness.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
