"""PNG plots of streamed cycles: estimate vs truth, error by phase, error by speed."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

Streams = dict[str, tuple[list[dict[str, np.ndarray]], pd.DataFrame]]


def plot_streams(streams: Streams, out_dir: Path, title: str = "") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    return [_examples(streams, out_dir / "phase_vs_truth.png", title),
            _by_phase(streams, out_dir / "phase_error_by_phase.png", title),
            _signed_by_phase(streams, out_dir / "phase_signed_error_by_phase.png", title),
            _by_speed(streams, out_dir / "phase_error_by_speed.png", title)]


def _examples(streams: Streams, path: Path, title: str) -> Path:
    fig, axes = plt.subplots(len(streams), 1, figsize=(10, 3.2 * len(streams)), squeeze=False)
    for ax, (name, (results, sub)) in zip(axes[:, 0], streams.items(), strict=True):
        speeds = sub["speed_m_s"].to_numpy(dtype=float)
        picks = np.argsort(speeds)[np.linspace(0, len(speeds) - 1, min(4, len(speeds))).astype(int)]
        offset = 0.0
        for i in picks:
            r = results[i]
            ax.plot(offset + r["t"], 100 * r["truth"], "k-", lw=1)
            ax.plot(offset + r["t"], np.where(r["valid"], 100 * r["phase"], np.nan), "C1-", lw=1.2)
            ax.text(offset, 103, f"{speeds[i]:.2f} m/s", fontsize=8)
            offset += r["t"][-1] + 0.3
        ax.set(ylabel="phase (%)", xlabel="time in the scored repetition (s), cycles side by side",
               title=f"{name}: estimate (orange) vs truth (black)", ylim=(-2, 110))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _by_phase(streams: Streams, path: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    edges = np.linspace(0, 1, 21)
    for name, (results, _sub) in streams.items():
        truth = np.concatenate([r["truth"] for r in results])
        err = np.concatenate([r["error"] for r in results])
        idx = np.clip(np.digitize(truth, edges) - 1, 0, len(edges) - 2)
        rmse = [100 * np.sqrt(np.nanmean(err[idx == b] ** 2)) if (idx == b).any() else np.nan
                for b in range(len(edges) - 1)]
        ax.plot(100 * (edges[:-1] + edges[1:]) / 2, rmse, "o-", label=name)
    ax.set(xlabel="true phase (%)", ylabel="circular RMSE (% of cycle)", title=f"error by phase {title}")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _signed_by_phase(streams: Streams, path: Path, title: str) -> Path:
    """Mean signed error over the true phase, per joint set and dataset: a lead (+) or lag (-) shows as
    a level, a timing error of one part of the cycle as a bump (issue 37)."""
    fig, axes = plt.subplots(1, len(streams), figsize=(6 * len(streams), 4), squeeze=False, sharey=True)
    edges = np.linspace(0, 1, 21)
    centres = 100 * (edges[:-1] + edges[1:]) / 2
    for ax, (name, (results, sub)) in zip(axes[0], streams.items(), strict=True):
        datasets = sub["dataset"].astype(str).to_numpy()
        for dataset in sorted(set(datasets)):
            mine = [r for r, d in zip(results, datasets, strict=True) if d == dataset]
            truth = np.concatenate([r["truth"] for r in mine])
            err = np.concatenate([r["error"] for r in mine])
            idx = np.clip(np.digitize(truth, edges) - 1, 0, len(edges) - 2)
            mean = [100 * np.nanmean(err[idx == b]) if np.isfinite(err[idx == b]).any() else np.nan
                    for b in range(len(edges) - 1)]
            ax.plot(centres, mean, "o-", ms=3, label=f"{dataset} ({len(mine)} cycles)")
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set(xlabel="true phase (%)", title=name)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("mean signed error (% of cycle, + = ahead)")
    fig.suptitle(f"signed phase error by phase {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _by_speed(streams: Streams, path: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (results, sub) in streams.items():
        per_cycle = [100 * np.sqrt(np.nanmean(r["error"] ** 2)) if np.isfinite(r["error"]).any() else np.nan
                     for r in results]
        ax.scatter(sub["speed_m_s"], per_cycle, s=6, alpha=0.5, label=name)
    ax.set(xlabel="walking speed (m/s)", ylabel="per-cycle circular RMSE (%)", title=f"error by speed {title}")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
