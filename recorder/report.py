"""`exo report FILE.mcap --out DIR`: an HTML page with PNG plots of a recording.

Plots: joint angles vs setpoints per joint, phase estimate (and simulator truth) per leg, gait
period, trajectory updates, latency histograms per key, faults and holds on a timeline; a summary
table of rates, latencies, drops and faults. Time axes are seconds since the first message.
Latency is receive time minus the message's own stamp, both on the wall clock via the
`wall_minus_monotonic_ns` offset the recorder stores in the file's metadata.
"""

from __future__ import annotations

import collections
import html
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import msgspec
import numpy as np

from recorder.reader import ScanResult, metadata_dict, scan, wall_minus_monotonic_ns
from shared import keys
from shared.messages import STATUS_HOLDING

SEVERITY_COLORS = {"info": "tab:blue", "warning": "tab:orange", "hold": "tab:red", "stop": "black"}


@dataclass
class Series:
    """The decoded messages of one key: receive times (s since start), latency (µs), bodies."""

    t_s: list[float] = field(default_factory=list)
    latency_us: list[float] = field(default_factory=list)
    bodies: list[dict[str, Any]] = field(default_factory=list)

    def column(self, name: str) -> np.ndarray:
        return np.array([b.get(name, math.nan) if b.get(name) is not None else math.nan for b in self.bodies],
                        dtype=float)


@dataclass
class Recording:
    series: dict[str, Series]
    start_wall_ns: int
    duration_s: float
    metadata: dict[str, dict[str, str]]
    complete: bool
    files: list[str]


def load_recording(paths: Iterable[str | Path]) -> Recording:
    raw: list[tuple[int, str, bytes, int | None]] = []
    meta: dict[str, dict[str, str]] = {}
    complete, files = True, []
    for path in paths:
        found = ScanResult()
        offset = None
        for channel, m in scan(path, found):
            if offset is None:
                offset = wall_minus_monotonic_ns(found)
            raw.append((m.log_time, channel.topic, m.data, offset))
        meta = meta or metadata_dict(found)
        complete = complete and found.complete
        files.append(str(path))
    raw.sort(key=lambda r: r[0])
    start = raw[0][0] if raw else 0
    series: dict[str, Series] = collections.defaultdict(Series)
    for log_time, key, data, offset in raw:
        try:
            body = msgspec.json.decode(data)
        except msgspec.DecodeError:
            continue
        if not isinstance(body, dict):
            continue
        s = series[key]
        s.t_s.append((log_time - start) / 1e9)
        stamp = body.get("stamp_ns")
        known = isinstance(stamp, int) and offset is not None
        s.latency_us.append((log_time - (stamp + offset)) / 1e3 if known else math.nan)
        s.bodies.append(body)
    duration = (raw[-1][0] - start) / 1e9 if raw else 0.0
    return Recording(dict(series), start, duration, meta, complete, files)


# -- plots ----------------------------------------------------------------------------------------
def _save(fig: plt.Figure, out_dir: Path, name: str) -> str:
    fig.tight_layout()
    fig.savefig(out_dir / name, dpi=90)
    plt.close(fig)
    return name


def plot_joints(rec: Recording, out_dir: Path) -> str | None:
    if not any(key in rec.series for leg, joint in keys.ALL_JOINTS
               for key in (keys.joint_state(leg, joint), keys.joint_setpoint(leg, joint))):
        return None
    fig, axes = plt.subplots(len(keys.JOINTS), len(keys.LEGS), figsize=(12, 8), sharex=True, squeeze=False)
    for col, leg in enumerate(keys.LEGS):
        for row, joint in enumerate(keys.JOINTS):
            ax = axes[row][col]
            for key, label, style in ((keys.joint_state(leg, joint), "measured", "-"),
                                      (keys.joint_setpoint(leg, joint), "setpoint", "--")):
                s = rec.series.get(key)
                if s is not None:
                    ax.plot(s.t_s, np.degrees(s.column("position_rad")), style, lw=1, label=label)
            ax.set_title(f"{leg} {joint}", fontsize=9)
            ax.set_ylabel("deg")
            ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    return _save(fig, out_dir, "joints.png")


def plot_phase(rec: Recording, out_dir: Path) -> str | None:
    if not any(keys.gait_phase(leg) in rec.series or keys.sim_phase(leg) in rec.series for leg in keys.LEGS):
        return None
    fig, axes = plt.subplots(len(keys.LEGS), 1, figsize=(12, 5), sharex=True, squeeze=False)
    for ax, leg in zip(axes[:, 0], keys.LEGS, strict=True):
        truth = rec.series.get(keys.sim_phase(leg))
        if truth is not None:
            ax.plot(truth.t_s, truth.column("phase"), ".", ms=2, color="gray", label="simulator truth")
        est = rec.series.get(keys.gait_phase(leg))
        if est is not None:
            valid = np.array([bool(b.get("valid")) for b in est.bodies])
            t, phase = np.array(est.t_s), est.column("phase")
            ax.plot(t[valid], phase[valid], ".", ms=2, label="estimate (valid)")
            ax.plot(t[~valid], phase[~valid], "x", ms=3, color="tab:red", label="estimate (invalid)")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(f"{leg} phase")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, out_dir, "phase.png")


def plot_period(rec: Recording, out_dir: Path) -> str | None:
    s = rec.series.get(keys.GAIT_PERIOD)
    if s is None:
        return None
    fig, ax = plt.subplots(figsize=(12, 3.5))
    t, period, std = np.array(s.t_s), s.column("period_s"), s.column("std_s")
    ax.plot(t, period, "-o", ms=3, label="period")
    ax.fill_between(t, period - 2 * std, period + 2 * std, alpha=0.2, label="±2 std")
    ax.plot(t, s.column("prior_s"), "--", label="prior (GPR)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("s")
    ax.legend(fontsize=7)
    return _save(fig, out_dir, "period.png")


def plot_trajectories(rec: Recording, out_dir: Path) -> str | None:
    found = [(leg, joint) for leg, joint in keys.ALL_JOINTS if keys.trajectory(leg, joint) in rec.series]
    if not found:
        return None
    fig, axes = plt.subplots(len(keys.JOINTS), len(keys.LEGS), figsize=(12, 8), squeeze=False)
    cmap = plt.get_cmap("viridis")
    for col, leg in enumerate(keys.LEGS):
        for row, joint in enumerate(keys.JOINTS):
            ax = axes[row][col]
            s = rec.series.get(keys.trajectory(leg, joint))
            ax.set_title(f"{leg} {joint}" + (f" ({len(s.bodies)} updates)" if s else ""), fontsize=9)
            if s is None:
                continue
            for t, body in zip(s.t_s, s.bodies, strict=True):
                color = cmap(t / rec.duration_s if rec.duration_s else 0.0)
                ax.plot(body.get("phase", []), np.degrees(body.get("position_rad", [])), color=color, lw=0.8,
                        alpha=0.7)
                ax.plot(body.get("knot_phase", []), np.degrees(body.get("knot_angle_rad", [])), "o", ms=2,
                        color=color)
            ax.set_xlabel("phase")
            ax.set_ylabel("deg")
    fig.suptitle("trajectory updates (colour: time in the recording)", fontsize=10)
    return _save(fig, out_dir, "trajectories.png")


def plot_latency(rec: Recording, out_dir: Path) -> str | None:
    usable = {k: np.array(s.latency_us) for k, s in sorted(rec.series.items())}
    usable = {k: v[np.isfinite(v)] for k, v in usable.items()}
    usable = {k: v for k, v in usable.items() if len(v)}
    if not usable:
        return None
    n = len(usable)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.3 * rows), squeeze=False)
    for ax, (key, lat) in zip(axes.flat, usable.items(), strict=False):
        ax.hist(np.clip(lat / 1e3, 0, None), bins=40)
        ax.set_title(key.removeprefix("exo/"), fontsize=7)
        ax.set_xlabel("ms", fontsize=7)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle("latency: receive time at the recorder minus the message's stamp", fontsize=9)
    return _save(fig, out_dir, "latency.png")


def _holds(rec: Recording) -> list[tuple[str, list[float]]]:
    """Per joint, times at which it was held (setpoint mode `hold` or the PCB's holding flag)."""
    out = []
    for leg, joint in keys.ALL_JOINTS:
        times: list[float] = []
        sp = rec.series.get(keys.joint_setpoint(leg, joint))
        if sp is not None:
            times += [t for t, b in zip(sp.t_s, sp.bodies, strict=True) if b.get("mode") in ("hold", "off")]
        st = rec.series.get(keys.joint_state(leg, joint))
        if st is not None:
            times += [t for t, b in zip(st.t_s, st.bodies, strict=True) if int(b.get("status", 0)) & STATUS_HOLDING]
        if times:
            out.append((f"hold {leg} {joint}", sorted(times)))
    return out


def plot_timeline(rec: Recording, out_dir: Path) -> str | None:
    faults = rec.series.get(keys.FAULT)
    holds = _holds(rec)
    if faults is None and not holds:
        return None
    rows: list[str] = []
    fig, ax = plt.subplots(figsize=(12, 1.5 + 0.3 * (len(holds) + 4)))
    if faults is not None:
        for t, b in zip(faults.t_s, faults.bodies, strict=True):
            label = f"fault {b.get('service')}:{b.get('code')}"
            if label not in rows:
                rows.append(label)
            marker = "o" if b.get("active", True) else "x"
            ax.plot(t, rows.index(label), marker, color=SEVERITY_COLORS.get(b.get("severity"), "gray"), ms=5)
    for label, times in holds:
        rows.append(label)
        ax.plot(times, [len(rows) - 1] * len(times), "|", color="tab:red", ms=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=7)
    ax.set_xlim(0, max(rec.duration_s, 1e-3))
    ax.set_xlabel("time (s)   (faults: o raised, x cleared; colour = severity)")
    return _save(fig, out_dir, "timeline.png")


# -- summary --------------------------------------------------------------------------------------
def summarize(rec: Recording) -> dict[str, Any]:
    per_key = {}
    for key, s in sorted(rec.series.items()):
        lat = np.array(s.latency_us)
        lat = lat[np.isfinite(lat)]
        per_key[key] = {
            "messages": len(s.bodies),
            "rate_hz": len(s.bodies) / rec.duration_s if rec.duration_s > 0 else 0.0,
            "latency_p50_ms": float(np.percentile(lat, 50) / 1e3) if len(lat) else None,
            "latency_p99_ms": float(np.percentile(lat, 99) / 1e3) if len(lat) else None,
        }
    recorder = rec.series.get(keys.health("recorder"))
    counters = recorder.bodies[-1].get("counters", {}) if recorder else {}
    faults = rec.series.get(keys.FAULT)
    fault_counts = collections.Counter(
        f"{b.get('severity')} {b.get('service')}:{b.get('code')}" for b in (faults.bodies if faults else [])
        if b.get("active", True))
    return {
        "files": rec.files,
        "complete": rec.complete,
        "duration_s": rec.duration_s,
        "messages": sum(v["messages"] for v in per_key.values()),
        "keys": per_key,
        "recorder": {k: counters.get(k, 0) for k in ("written", "drops", "lost", "gaps", "malformed", "files")},
        "faults": dict(fault_counts),
        "software": rec.metadata.get("software", {}),
    }


def _table(header: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}"
        return html.escape("—" if v is None else str(v))

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def write_html(summary: dict[str, Any], plots: list[str], out_dir: Path) -> Path:
    sw = summary["software"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>exo-hlc recording report</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;font-size:13px}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}td:first-child{text-align:left}"
        "img{max-width:100%;border:1px solid #eee;margin:8px 0}</style></head><body>",
        "<h1>exo-hlc recording report</h1>",
        f"<p>{html.escape(', '.join(summary['files']))} — {summary['duration_s']:.1f} s, {summary['messages']} "
        f"messages, {'complete' if summary['complete'] else 'TRUNCATED (recover with exo record --recover)'}; "
        f"software {html.escape(sw.get('version', '?'))} @ {html.escape(sw.get('git_commit', '?')[:12])}</p>",
        "<h2>Recorder</h2>",
        _table(list(summary["recorder"]), [list(summary["recorder"].values())]),
        "<h2>Faults</h2>",
        _table(["fault", "count"], [[k, v] for k, v in sorted(summary["faults"].items())]) if summary["faults"]
        else "<p>none</p>",
        "<h2>Keys</h2>",
        _table(["key", "messages", "rate (Hz)", "latency p50 (ms)", "latency p99 (ms)"],
               [[k, v["messages"], v["rate_hz"], v["latency_p50_ms"], v["latency_p99_ms"]]
                for k, v in summary["keys"].items()]),
        "<h2>Plots</h2>",
        *(f"<h3>{html.escape(p.removesuffix('.png'))}</h3><img src='{html.escape(p)}' alt='{html.escape(p)}'>"
          for p in plots),
        "</body></html>",
    ]
    path = out_dir / "index.html"
    path.write_text("\n".join(parts))
    return path


PLOTS = (plot_joints, plot_phase, plot_period, plot_trajectories, plot_latency, plot_timeline)


def report(paths: Iterable[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """Write `index.html` and the PNG plots into `out_dir`; returns the summary (plus `plots`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = load_recording(paths)
    plots = [name for plot in PLOTS if (name := plot(rec, out_dir)) is not None]
    summary = summarize(rec)
    summary["plots"] = plots
    summary["index"] = str(write_html(summary, plots, out_dir))
    return summary
