"""`exo report FILE.mcap ... --out DIR`: an HTML page with PNG plots per run, readable at 20 s and at 1 h.

Files are grouped into runs first (`group_runs`: the `run_id` of their `recording` metadata, which
every file of a rotated series shares): one run gives `DIR/index.html`; several give one report per
run in `DIR/<run>/` and an index of them in `DIR/index.html`, never one merged timeline.

A report holds: a header (files, run id, start, software, models, pilot profiles, pilot commands,
completeness with drops, gaps and malformed explained); an overview of the whole run (joints as
envelopes, tracking error, phase valid share and error against the simulator's truth, period,
trajectory updates, loop latency, recorder lag, faults and holds with the commands); and zoomed
windows of a few seconds (the start of walking, a steady stretch, each distinct fault) with every
sample. Time axes are seconds since the first message, on the senders' own stamps (`stamp_ns` on the
wall clock via the recorder's `wall_minus_monotonic_ns`), so a recorder that lags does not move
anything. Loop latency comes from the services' stamps (CAN frame arrival `input_stamp_ns` →
phase / setpoint `stamp_ns`, and the bridge's own CAN-in → setpoint-on-the-bus figures in its
health); "recorder lag" (receive time at the recorder minus stamp) is shown apart: it measures the
recorder, not the loop.
"""

from __future__ import annotations

import collections
import html
import itertools
import json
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
from matplotlib.lines import Line2D

from recorder.reader import (
    ScanResult,
    SeqCheck,
    SeqGap,
    lost_in_recorder,
    metadata_dict,
    scan,
    unheard_in_recorder,
    wall_minus_monotonic_ns,
)
from shared import keys
from shared.messages import SEVERITY_RANK, STATUS_HOLDING

SEVERITY_COLORS = {"info": "tab:blue", "warning": "tab:orange", "hold": "tab:red", "stop": "black"}
LEG_COLORS = {"left": "tab:blue", "right": "tab:orange"}
WINDOW_S = 4.0  # zoomed windows: every sample of a few gait cycles
MAX_FAULT_WINDOWS = 4
FULL_DETAIL_S = 60.0  # up to this duration the overview draws every sample; longer runs get envelopes
MAX_GAPS_LISTED = 200

EXPLAIN = {
    "drops": "received by the recorder but not queued (its queue was full): lost in the recorder",
    "lost": "queued but not written (disk or I/O errors): lost in the recorder",
    "gaps": "missing from a publisher's seq before reaching the recorder: shed in transport (streams use "
            "congestion control DROP, so an overloaded machine sheds samples rather than block the loop)",
    "malformed": "payloads that violate their key's schema: kept verbatim on a separate channel, left out of "
                 "the plots",
}


@dataclass
class Series:
    """The decoded messages of one key: times (s since start, on the sender's stamp where it has one),
    recorder lag (ms: receive time minus stamp), bodies; seq gaps and malformed payloads counted."""

    t_s: Any = field(default_factory=list)  # list while loading, then a numpy array
    lag_ms: Any = field(default_factory=list)
    bodies: list[dict[str, Any]] = field(default_factory=list)
    gaps: int = 0
    copies: int = 0  # written twice (by a restarted recorder), counted once
    malformed: int = 0

    def column(self, name: str) -> np.ndarray:
        return np.array([b.get(name) if b.get(name) is not None else math.nan for b in self.bodies], dtype=float)

    def times(self) -> np.ndarray:
        return np.array(self.t_s, dtype=float)


@dataclass
class Recording:
    series: dict[str, Series]
    start_wall_ns: int
    offset_ns: int | None  # wall minus monotonic of the run's first file
    duration_s: float
    metadata: dict[str, dict[str, str]]
    complete: bool
    files: list[str]
    gaps: list[SeqGap] = field(default_factory=list)  # what the files lack, per publisher (from seq)
    lost: dict[str, int] = field(default_factory=dict)  # per key, what the recorder could not record
    unheard: list[str] = field(default_factory=list)  # processes whose last words the recorder missed

    def get(self, key: str) -> Series | None:
        return self.series.get(key)

    def mono_to_s(self, stamp_ns: np.ndarray) -> np.ndarray:
        return (stamp_ns + (self.offset_ns or 0) - self.start_wall_ns) / 1e9


# -- runs -----------------------------------------------------------------------------------------
@dataclass
class Run:
    run_id: str
    files: list[str]
    start_utc: str
    label: str


def _file_info(path: str | Path) -> dict[str, str]:
    """The `recording` metadata of one file (it precedes any message: only the head is read)."""
    found = ScanResult()
    next(scan(path, found), None)
    return metadata_dict(found).get("recording", {})


def group_runs(paths: Iterable[str | Path]) -> list[Run]:
    """Files grouped into runs, in start order; files in index order within a run. Files without a
    run id (written before there was one) form a run with the files of the same series name
    (`first_file`) in the same folder."""
    groups: dict[str, list[tuple[int, str, str]]] = collections.defaultdict(list)
    for path in dict.fromkeys(str(p) for p in paths):
        info = _file_info(path)
        run_id = info.get("run_id") or f"{Path(path).parent}/{info.get('first_file') or Path(path).name}"
        groups[run_id].append((int(info.get("file_index", 0) or 0), info.get("start_utc", ""), path))
    runs = []
    for run_id, files in groups.items():
        files.sort()
        runs.append(Run(run_id, [f for _, _, f in files], min(s for _, s, _ in files), Path(files[0][2]).stem))
    runs.sort(key=lambda r: (r.start_utc, r.label))
    seen: collections.Counter[str] = collections.Counter()
    for run in runs:  # one folder per run, unique even where two series share a name
        seen[run.label] += 1
        if seen[run.label] > 1:
            run.label = f"{run.label}-{seen[run.label]}"
    return runs


# -- loading --------------------------------------------------------------------------------------
class _Slim(msgspec.Struct, gc=False):
    """The fields the report uses of a high-rate stream message (joint states, setpoints, phases, CAN
    batches): an hour holds ~10 million of them, so neither their payloads nor full dicts are kept."""

    stamp_ns: int | None = None
    seq: int | None = None
    source: str | None = None
    position_rad: float | None = None
    mode: str | None = None
    status: int | None = None
    phase: float | None = None
    valid: bool | None = None
    input_stamp_ns: int | None = None

    def get(self, name: str, default: Any = None) -> Any:
        return getattr(self, name, default)


_slim = msgspec.json.Decoder(_Slim)
STREAMS = (keys.ALL_JOINT_STATES, keys.ALL_JOINT_SETPOINTS, keys.ALL_GAIT_PHASES, "exo/sim/*/phase", "exo/can/*")


def _decode(key: str, data: bytes, slim: bool) -> Any:
    try:
        body = _slim.decode(data) if slim else msgspec.json.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return body if slim or isinstance(body, dict) else None


def load_recording(paths: Iterable[str | Path]) -> Recording:
    """The files of ONE run (see `group_runs`), decoded as they are read (payloads are not kept)."""
    meta: dict[str, dict[str, str]] = {}
    complete, files = True, []
    series: dict[str, Series] = collections.defaultdict(Series)
    wall: dict[str, list[int]] = collections.defaultdict(list)
    slim: dict[str, bool] = {}
    check = SeqCheck()
    results: list[ScanResult] = []
    first_offset: int | None = None
    for path in paths:
        found = ScanResult()
        offset = None
        for channel, m in scan(path, found):
            if offset is None:
                offset = wall_minus_monotonic_ns(found)
                first_offset = offset if first_offset is None else first_offset
            key = channel.topic
            s = series[key]
            if channel.metadata.get("malformed") == "true":
                s.malformed += 1
                continue
            if key not in slim:
                slim[key] = any(keys_match(p, key) for p in STREAMS)
            body = _decode(key, m.data, slim[key])
            if body is None:
                continue
            stamp, seq, source = body.get("stamp_ns"), body.get("seq"), str(body.get("source"))
            if not check.keep(key, source, seq, stamp):
                continue  # written again by a restarted recorder
            known = isinstance(stamp, int) and offset is not None
            t_wall = stamp + offset if known else m.log_time
            wall[key].append(t_wall)
            s.lag_ms.append((m.log_time - t_wall) / 1e6 if known else math.nan)
            s.bodies.append(body)
        meta = meta or metadata_dict(found)
        results.append(found)
        complete = complete and found.complete
        files.append(str(path))
    starts = [min(w) for w in wall.values() if w]
    start = min(starts) if starts else 0
    end = max((max(w) for w in wall.values() if w), default=start)
    for key, w in wall.items():
        s = series[key]
        t = (np.array(w, dtype=np.int64) - start) / 1e9
        order = np.argsort(t, kind="stable")  # on the senders' stamps (the recorder may reorder)
        s.t_s = t[order]  # arrays from here on: a third of the memory of lists of floats
        s.lag_ms = np.asarray(s.lag_ms, dtype=float)[order]
        s.bodies = [s.bodies[i] for i in order]
    for key, n in check.gaps_by_key().items():
        series[key].gaps = n
    for key, n in check.copies.items():
        series[key].copies = n
    return Recording(dict(series), start, first_offset, (end - start) / 1e9, meta, complete, files,
                     check.gaps, lost_in_recorder(results), unheard_in_recorder(results))


# -- derived --------------------------------------------------------------------------------------
def _binned(t: np.ndarray, v: np.ndarray, width: float) -> tuple[np.ndarray, ...]:
    """Per bin of `width` s: centre, min, max, RMS of the finite values (NaN where empty)."""
    if not len(t):
        return (np.empty(0),) * 4
    edges = np.arange(t.min(), t.max() + width, width)
    idx = np.clip(np.digitize(t, edges) - 1, 0, len(edges) - 1)
    n = len(edges)
    lo, hi, rms = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    ok = np.isfinite(v)
    for b in np.unique(idx[ok]):
        vals = v[ok & (idx == b)]
        lo[b], hi[b], rms[b] = vals.min(), vals.max(), math.sqrt(float(np.mean(vals**2)))
    return edges + width / 2, lo, hi, rms


def _breaks(t: np.ndarray, v: np.ndarray, gap_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """`t`, `v` with a NaN wherever no sample came for `gap_s`: a line must not bridge silence."""
    if len(t) < 2:
        return t, v
    cut = np.flatnonzero(np.diff(t) > gap_s) + 1
    return np.insert(t.astype(float), cut, np.nan), np.insert(v.astype(float), cut, np.nan)


def bin_width(rec: Recording) -> float:
    """Overview bins: at least a gait cycle or two (shorter ones alias with the gait), ~300 per run."""
    return max(2.0, rec.duration_s / 300.0)


def tracking_error(rec: Recording, leg: str, joint: str) -> tuple[np.ndarray, np.ndarray]:
    """(time s, setpoint − measured in deg) at each tracking setpoint, the measured angle interpolated."""
    sp, st = rec.get(keys.joint_setpoint(leg, joint)), rec.get(keys.joint_state(leg, joint))
    if sp is None or st is None or len(st.bodies) < 2:
        return np.empty(0), np.empty(0)
    t_sp, t_st = sp.times(), st.times()
    track = np.array([b.get("mode") == "track" for b in sp.bodies])
    inside = (t_sp >= t_st[0]) & (t_sp <= t_st[-1]) & track
    measured = np.interp(t_sp[inside], t_st, st.column("position_rad"))
    return t_sp[inside], np.degrees(sp.column("position_rad")[inside] - measured)


def loop_latency_ms(rec: Recording, key_pattern: str) -> tuple[np.ndarray, np.ndarray]:
    """(time s, ms) from the CAN frame's arrival (`input_stamp_ns`) to the message's own stamp."""
    ts, lat = [], []
    for key, s in rec.series.items():
        if not keys_match(key_pattern, key):
            continue
        for t, b in zip(s.t_s, s.bodies, strict=True):
            if isinstance(b.get("input_stamp_ns"), int) and isinstance(b.get("stamp_ns"), int):
                ts.append(t)
                lat.append((b.get("stamp_ns") - b.get("input_stamp_ns")) / 1e6)
    order = np.argsort(ts)
    return np.array(ts)[order], np.array(lat)[order]


def keys_match(pattern: str, key: str) -> bool:
    from shared.keys import matches

    return matches(pattern, key)


def bridge_latency(rec: Recording) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The bridge's own latency figures (µs → ms) over time, from `exo/health/bridge`."""
    h = rec.get(keys.health("bridge"))
    if h is None:
        return np.empty(0), {}
    names = sorted({k for b in h.bodies for k in (b.get("latency_us") or {})})
    values = {n: np.array([(b.get("latency_us") or {}).get(n, math.nan) for b in h.bodies], dtype=float) / 1e3
              for n in names}
    return h.times(), values


def _percentiles(v: np.ndarray) -> dict[str, float | None]:
    v = v[np.isfinite(v)]
    if not len(v):
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": len(v), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def service_stalls(rec: Recording) -> dict[str, dict[str, Any]]:
    """Per service, the windows its health reported it could not run (`Health.stalls_ns`: a tick that
    ran >= 10 ms late, the bridge's watchdog too; a service's start-up is the first): how many, their
    total, the longest and when it began (s since the start)."""
    out: dict[str, dict[str, Any]] = {}
    for key, series in sorted(rec.series.items()):
        if not keys_match(keys.ALL_HEALTH, key):
            continue
        windows = [(int(a), int(b)) for body in series.bodies for a, b in body.get("stalls_ns") or () if b > a]
        if not windows:
            continue
        a, b = max(windows, key=lambda w: w[1] - w[0])
        out[key.rsplit("/", 1)[-1]] = {"count": len(windows), "total_ms": sum(w1 - w0 for w0, w1 in windows) / 1e6,
                                       "longest_ms": (b - a) / 1e6, "longest_at_s": float(rec.mono_to_s(np.int64(a)))}
    return out


def fault_events(rec: Recording) -> list[dict[str, Any]]:
    s = rec.get(keys.FAULT)
    if s is None:
        return []
    return [{**b, "t": t} for t, b in zip(s.t_s, s.bodies, strict=True)]


def commands(rec: Recording) -> list[dict[str, Any]]:
    """Pilot commands that changed something (the simulator re-announces the same one every few s)."""
    s = rec.get(keys.PILOT_COMMAND)
    out: list[dict[str, Any]] = []
    for t, b in zip(s.t_s, s.bodies, strict=True) if s else ():
        if out and (out[-1]["mode"], out[-1]["speed_m_s"]) == (b.get("mode"), b.get("speed_m_s")):
            out[-1]["repeats"] += 1
            continue
        out.append({"t": t, "mode": b.get("mode"), "speed_m_s": b.get("speed_m_s"), "source": b.get("source"),
                    "repeats": 0})
    return out


def profiles(rec: Recording) -> list[dict[str, Any]]:
    s = rec.get(keys.PILOT_PROFILE)
    out: list[dict[str, Any]] = []
    fields = ("age_years", "sex", "height_m", "mass_kg")
    for t, b in zip(s.t_s, s.bodies, strict=True) if s else ():
        value = {f: b.get(f) for f in fields}
        if not out or {f: out[-1][f] for f in fields} != value:
            out.append({"t": t, **value, "source": b.get("source")})
    return out


def windows(rec: Recording) -> list[tuple[str, float, float]]:
    """Zoomed windows: the start of walking, the middle of the longest tracking stretch, and each
    distinct fault (every hold/stop, the first of each other code), merged where they overlap."""
    out: list[tuple[str, float, float]] = []
    sp = rec.get(keys.joint_setpoint("left", "knee_flexion"))
    if sp is not None and sp.bodies:
        t = sp.times()
        track = np.array([b.get("mode") == "track" for b in sp.bodies])
        first = t[track][0] if track.any() else t[0]
        out.append(("start of walking" if track.any() else "start", max(0.0, first - 0.5), first - 0.5 + WINDOW_S))
        if track.any() and rec.duration_s > 3 * WINDOW_S:
            breaks = np.flatnonzero(~track | (np.diff(t, prepend=t[0]) > 0.1))
            bounds = np.concatenate([[0], breaks, [len(t)]])
            a, b = max(itertools.pairwise(bounds), key=lambda ab: t[min(ab[1], len(t)) - 1] - t[ab[0]])
            mid = (t[a] + t[min(b, len(t)) - 1]) / 2
            out.append(("steady walking", mid - WINDOW_S / 2, mid + WINDOW_S / 2))
    seen_codes: set[str] = set()
    picked = 0
    for f in fault_events(rec):
        code = f"{f.get('service')}:{f.get('code')}"
        if not f.get("active", True) or picked >= MAX_FAULT_WINDOWS:
            continue
        severe = SEVERITY_RANK.get(f.get("severity"), 0) >= SEVERITY_RANK["hold"]
        if (code in seen_codes and not severe) or any(abs(f["t"] - (a + b) / 2) < WINDOW_S for _, a, b in out):
            seen_codes.add(code)
            continue
        seen_codes.add(code)
        t0 = max(0.0, min(f["t"] - WINDOW_S / 4, rec.duration_s - WINDOW_S))  # inside the run
        out.append((f"fault {code} ({f.get('severity')})", t0, t0 + WINDOW_S))
        picked += 1
    return out


# -- plots ----------------------------------------------------------------------------------------
def _save(fig: plt.Figure, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name, dpi=90)
    plt.close(fig)
    return name


def _mark_commands(ax: plt.Axes, rec: Recording, label: bool = False) -> None:
    """Pilot commands as dotted lines; labels where they do not overlap the previous one."""
    last = -math.inf
    for c in commands(rec):
        ax.axvline(c["t"], color="tab:green", lw=0.8, ls=":")
        if label and c["t"] - last > 0.03 * max(rec.duration_s, 1e-3):
            last = c["t"]
            ax.annotate(f"{c['mode']} {c['speed_m_s']:.2g}", (c["t"], 1.0), xycoords=("data", "axes fraction"),
                        fontsize=7, color="tab:green", rotation=90, va="top", ha="right")


def plot_joints(rec: Recording, out_dir: Path) -> str | None:
    """Overview: every sample for short runs; for long ones the measured range per bin (envelope) and
    the setpoint's, which stay readable at any length."""
    if not any(rec.get(keys.joint_state(leg, j)) or rec.get(keys.joint_setpoint(leg, j)) for leg, j in keys.ALL_JOINTS):
        return None
    detail = rec.duration_s <= FULL_DETAIL_S
    fig, axes = plt.subplots(len(keys.JOINTS), len(keys.LEGS), figsize=(13, 8), sharex=True, squeeze=False,
                             layout="constrained")
    for col, leg in enumerate(keys.LEGS):
        for row, joint in enumerate(keys.JOINTS):
            ax = axes[row][col]
            for key, label, color in ((keys.joint_state(leg, joint), "measured", "tab:blue"),
                                      (keys.joint_setpoint(leg, joint), "setpoint", "tab:red")):
                s = rec.get(key)
                if s is None:
                    continue
                v = np.degrees(s.column("position_rad"))
                if detail:
                    ax.plot(*_breaks(s.times(), v), lw=0.7, color=color, label=label)
                else:
                    c, lo, hi, _ = _binned(s.times(), v, bin_width(rec))
                    ax.fill_between(c, lo, hi, color=color, alpha=0.35, lw=0,
                                    label=f"{label} (range per {bin_width(rec):.2g} s)")
            _mark_commands(ax, rec, label=row == 0)
            ax.set_title(f"{leg} {joint}", fontsize=9)
            ax.set_ylabel("angle (deg)")
            ax.legend(fontsize=7, loc="lower right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)   (dotted green: pilot commands)")
    fig.suptitle("joint angles, whole run" + ("" if detail else " (zoomed windows below show every sample)"),
                 fontsize=10)
    return _save(fig, out_dir, "joints.png")


def plot_tracking(rec: Recording, out_dir: Path) -> str | None:
    errors = {(leg, j): tracking_error(rec, leg, j) for leg, j in keys.ALL_JOINTS}
    if not any(len(t) for t, _ in errors.values()):
        return None
    width = bin_width(rec)
    # Only the replaying simulator publishes the true phase: there the joints play a recorded person.
    replayed = rec.get(keys.sim_phase("left")) is not None
    meaning = ("replay: the controller's mismatch with the recorded person" if replayed
               else "closed loop: the drives' lag behind the setpoints")
    fig, axes = plt.subplots(len(keys.JOINTS), 1, figsize=(13, 7), sharex=True, squeeze=False, layout="constrained")
    fig.suptitle(f"tracking error ({meaning})", fontsize=10)
    for row, joint in enumerate(keys.JOINTS):
        ax = axes[row][0]
        for leg in keys.LEGS:
            t, e = errors[(leg, joint)]
            if not len(t):
                continue
            c, lo, hi, rms = _binned(t, e, width)
            ax.plot(c, rms, color=LEG_COLORS[leg], lw=1.2, label=f"{leg}: RMS per {width:.2g} s")
            ax.plot(c, np.fmax(np.abs(lo), np.abs(hi)), color=LEG_COLORS[leg], lw=0.6, alpha=0.5,
                    label=f"{leg}: max |error|")
        _mark_commands(ax, rec, label=row == 0)
        ax.set_ylabel("deg")
        ax.set_title(f"{joint}: tracking error, setpoint − measured (tracking setpoints only)", fontsize=9)
        ax.legend(fontsize=7, loc="upper right", ncols=2)
        ax.set_ylim(bottom=0)
    axes[-1][0].set_xlabel("time (s)")
    return _save(fig, out_dir, "tracking.png")


def plot_phase(rec: Recording, out_dir: Path) -> str | None:
    """Overview: share of valid estimates and circular error against the simulator's truth, per bin."""
    if not any(rec.get(keys.gait_phase(leg)) for leg in keys.LEGS):
        return None
    width = bin_width(rec)
    fig, (ax_v, ax_e) = plt.subplots(2, 1, figsize=(13, 5), sharex=True, layout="constrained")
    for leg in keys.LEGS:
        est = rec.get(keys.gait_phase(leg))
        if est is None:
            continue
        t, valid = est.times(), np.array([bool(b.get("valid")) for b in est.bodies], dtype=float)
        c, _lo, _hi, _ = _binned(t, valid, width)
        share = np.array([valid[(t >= x - width / 2) & (t < x + width / 2)].mean()
                          if ((t >= x - width / 2) & (t < x + width / 2)).any() else np.nan for x in c])
        ax_v.plot(c, share, color=LEG_COLORS[leg], label=leg)
        err = phase_error(rec, leg)
        if err is not None:
            c, _lo, hi, rms = _binned(err[0], err[1], width)
            ax_e.plot(c, rms, color=LEG_COLORS[leg], label=f"{leg}: RMS")
            ax_e.plot(c, hi, color=LEG_COLORS[leg], lw=0.6, alpha=0.5, label=f"{leg}: max")
    for ax in (ax_v, ax_e):
        _mark_commands(ax, rec)
    ax_v.set_ylabel("valid share")
    ax_v.set_ylim(-0.05, 1.05)
    ax_v.set_title(f"phase estimate: share of valid samples per {width:.2g} s", fontsize=9)
    ax_v.legend(fontsize=7, loc="lower right")
    ax_e.set_ylabel("% of a cycle")
    ax_e.set_ylim(bottom=0)
    ax_e.set_title("circular error of valid estimates against the simulator's truth"
                   if any(rec.get(keys.sim_phase(leg)) for leg in keys.LEGS) else "no simulator truth recorded",
                   fontsize=9)
    if ax_e.get_legend_handles_labels()[0]:  # a closed-loop run has no truth to score: no error lines
        ax_e.legend(fontsize=7, loc="upper right", ncols=2)
    ax_e.set_xlabel("time (s)   (dotted green: pilot commands)")
    return _save(fig, out_dir, "phase.png")


def phase_error(rec: Recording, leg: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(time s, |circular error| in % of a cycle) of the valid estimates, truth interpolated on the circle."""
    est, truth = rec.get(keys.gait_phase(leg)), rec.get(keys.sim_phase(leg))
    if est is None or truth is None or len(truth.bodies) < 2:
        return None
    valid = np.array([bool(b.get("valid")) for b in est.bodies])
    t = est.times()[valid]
    if not len(t):
        return None
    stamps = np.array([b.get("input_stamp_ns") or b.get("stamp_ns")
                       for b, ok in zip(est.bodies, valid, strict=True) if ok], dtype=float)
    t_at = rec.mono_to_s(stamps)  # the estimate describes its input sample's instant
    unwrapped = np.unwrap(truth.column("phase") * 2 * np.pi) / (2 * np.pi)
    truth_at = np.interp(t_at, truth.times(), unwrapped) % 1.0
    # The simulator's truth is its tables' convention, the models' own: a re-referenced estimate's
    # offset (GaitPhase.phase_offset) is a convention, not an error.
    offset = np.array([float(b.get("phase_offset") or 0.0) for b, ok in zip(est.bodies, valid, strict=True) if ok])
    d = (est.column("phase")[valid] - offset - truth_at + 0.5) % 1.0 - 0.5
    inside = (t_at >= truth.t_s[0]) & (t_at <= truth.t_s[-1])
    return t[inside], 100 * np.abs(d[inside])


def plot_window(rec: Recording, out_dir: Path, index: int, title: str, t0: float, t1: float) -> str | None:
    """One zoomed window: every sample of angles, setpoints (hold shaded), phase and truth; faults marked."""
    fig, axes = plt.subplots(len(keys.JOINTS) + 1, len(keys.LEGS), figsize=(13, 9), sharex=True, squeeze=False,
                             layout="constrained")
    faults = [f for f in fault_events(rec) if t0 <= f["t"] <= t1 and f.get("active", True)]
    for col, leg in enumerate(keys.LEGS):
        for row, joint in enumerate(keys.JOINTS):
            ax = axes[row][col]
            for key, label, style, color in ((keys.joint_state(leg, joint), "measured", "-", "tab:blue"),
                                             (keys.joint_setpoint(leg, joint), "setpoint", "--", "tab:red")):
                s = rec.get(key)
                if s is None:
                    continue
                t = s.times()
                m = (t >= t0) & (t <= t1)
                ax.plot(*_breaks(t[m], np.degrees(s.column("position_rad")[m])), style, color=color, lw=1,
                        label=label)
                if label == "setpoint":
                    held = np.array([b.get("mode") != "track" for b in s.bodies])[m]
                    if held.any():
                        ax.fill_between(t[m], 0, 1, where=held, transform=ax.get_xaxis_transform(), color="tab:red",
                                        alpha=0.1, lw=0, label="setpoint hold/off")
            ax.set_title(f"{leg} {joint}", fontsize=9)
            ax.set_ylabel("deg")
        ax = axes[-1][col]
        truth = rec.get(keys.sim_phase(leg))
        if truth is not None:
            t = truth.times()
            m = (t >= t0) & (t <= t1)
            ax.plot(t[m], truth.column("phase")[m], ".", ms=2, color="gray", label="simulator truth")
        est = rec.get(keys.gait_phase(leg))
        if est is not None:
            t, phase = est.times(), est.column("phase")
            valid = np.array([bool(b.get("valid")) for b in est.bodies])
            m = (t >= t0) & (t <= t1)
            ax.plot(t[m & valid], phase[m & valid], ".", ms=2, color="tab:blue", label="estimate (valid)")
            ax.plot(t[m & ~valid], phase[m & ~valid], "x", ms=3, color="tab:red", label="estimate (invalid)")
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel("phase (cycles)")
        ax.set_xlabel("time (s)")
    for ax in axes.flat:
        for f in faults:
            ax.axvline(f["t"], color=SEVERITY_COLORS.get(f.get("severity"), "gray"), lw=0.8)
        for c in commands(rec):
            if t0 <= c["t"] <= t1:
                ax.axvline(c["t"], color="tab:green", lw=0.8, ls=":")
        ax.set_xlim(t0, t1)
    for row in range(len(keys.JOINTS) + 1):
        handles, labels = axes[row][0].get_legend_handles_labels()
        if handles:
            axes[row][0].legend(handles, labels, fontsize=7, loc="upper right")
    marks = f" — solid lines: {len(faults)} faults raised (colour = severity)" if faults else ""
    fig.suptitle(f"{title}: {t0:.1f}–{t1:.1f} s{marks}; dotted green: pilot commands", fontsize=10)
    return _save(fig, out_dir, f"window{index}.png")


def plot_period(rec: Recording, out_dir: Path) -> str | None:
    s = rec.get(keys.GAIT_PERIOD)
    if s is None:
        return None
    fig, ax = plt.subplots(figsize=(13, 3.5), layout="constrained")
    t, period, std, prior = s.times(), s.column("period_s"), s.column("std_s"), s.column("prior_s")
    ax.plot(t, period, "-", lw=1, marker="o" if len(t) < 200 else None, ms=3, label="period (adapted)")
    ax.fill_between(t, np.clip(period - 2 * std, 0, None), period + 2 * std, alpha=0.2, label="±2 std (clipped at 0)")
    ax.plot(t, prior, "--", lw=1, label="prior (GPR)")
    _mark_commands(ax, rec, label=True)
    values = np.concatenate([period[np.isfinite(period)], prior[np.isfinite(prior)]])
    if len(values):
        ax.set_ylim(0, 1.3 * float(np.max(values)))  # a wide band must not flatten the period itself
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gait period (s)")
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, out_dir, "period.png")


def plot_trajectories(rec: Recording, out_dir: Path) -> str | None:
    found = [(leg, joint) for leg, joint in keys.ALL_JOINTS if keys.trajectory(leg, joint) in rec.series]
    if not found:
        return None
    fig, axes = plt.subplots(len(keys.JOINTS), len(keys.LEGS), figsize=(13, 8), squeeze=False, layout="constrained")
    cmap = plt.get_cmap("viridis")
    norm = matplotlib.colors.Normalize(0, max(rec.duration_s, 1e-3))
    for col, leg in enumerate(keys.LEGS):
        for row, joint in enumerate(keys.JOINTS):
            ax = axes[row][col]
            s = rec.get(keys.trajectory(leg, joint))
            ax.set_title(f"{leg} {joint}" + (f" ({len(s.bodies)} updates)" if s else ""), fontsize=9)
            if s is None:
                continue
            for t, body in zip(s.t_s, s.bodies, strict=True):
                color = cmap(norm(t))
                ax.plot(body.get("phase", []), np.degrees(body.get("position_rad", [])), color=color, lw=0.8, alpha=0.6)
                ax.plot(body.get("knot_phase", []), np.degrees(body.get("knot_angle_rad", [])), "o", ms=2, color=color)
            ax.set_xlabel("phase (cycles)")
            ax.set_ylabel("deg")
    fig.colorbar(matplotlib.cm.ScalarMappable(norm, cmap), ax=axes, label="time of the update (s)", shrink=0.6)
    fig.suptitle("trajectory updates over the gait cycle (dots: key points)", fontsize=10)
    return _save(fig, out_dir, "trajectories.png")


def plot_latency(rec: Recording, out_dir: Path) -> str | None:
    """Loop latency from the services' own stamps, over time and as a distribution."""
    lines = {"CAN frame → phase estimate": loop_latency_ms(rec, keys.ALL_GAIT_PHASES),
             "CAN frame → setpoint computed": loop_latency_ms(rec, keys.ALL_JOINT_SETPOINTS)}
    lines = {k: v for k, v in lines.items() if len(v[0])}
    t_b, bridge = bridge_latency(rec)
    if not lines and not bridge:
        return None
    fig, (ax_t, ax_d) = plt.subplots(1, 2, figsize=(13, 4), width_ratios=(2, 1), layout="constrained")
    width = bin_width(rec)
    for (name, (t, lat)), color in zip(lines.items(), ("tab:blue", "tab:red"), strict=False):
        c, _lo, hi, _ = _binned(t, lat, width)
        p99 = np.array([np.percentile(lat[(t >= x - width / 2) & (t < x + width / 2)], 99)
                        if ((t >= x - width / 2) & (t < x + width / 2)).any() else np.nan for x in c])
        ax_t.plot(c, p99, color=color, lw=1, label=f"{name}: p99 per {width:.2g} s")
        ax_t.plot(c, hi, color=color, lw=0.5, alpha=0.4, label=f"{name}: max")
        v = np.sort(lat)
        ax_d.plot(np.clip(v, 1e-3, None), np.linspace(0, 1, len(v)), color=color,
                  label=f"{name}\np50 {np.percentile(v, 50):.2f} ms, p99 {np.percentile(v, 99):.2f} ms")
    for name, color in (("can_to_setpoint_p99", "black"), ("can_to_setpoint_p50", "gray")):
        if name in bridge:
            ax_t.plot(t_b, bridge[name], color=color, lw=1, ls="--", label=f"bridge: CAN in → setpoint on the bus, "
                                                                             f"{name[-3:]} (its health)")
    _mark_commands(ax_t, rec)
    ax_t.set_yscale("log")
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("latency (ms)")
    ax_t.set_title("control-loop latency, from the services' own stamps", fontsize=9)
    ax_t.legend(fontsize=7, loc="upper right")
    ax_d.set_xscale("log")
    ax_d.set_xlabel("latency (ms)")
    ax_d.set_ylabel("share of samples")
    ax_d.set_title("distribution", fontsize=9)
    if ax_d.has_data():
        ax_d.legend(fontsize=7, loc="lower right")
    return _save(fig, out_dir, "latency.png")


LAG_GROUPS = (("joint states", keys.ALL_JOINT_STATES), ("setpoints", keys.ALL_JOINT_SETPOINTS),
              ("phase", keys.ALL_GAIT_PHASES), ("CAN batches", "exo/can/*"), ("health", keys.ALL_HEALTH),
              ("events (faults, pilot, period)", "exo/fault"))


def recorder_lag_groups(rec: Recording) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, pattern in LAG_GROUPS:
        values = [np.array(s.lag_ms) for k, s in rec.series.items() if keys_match(pattern, k)
                  or (name.startswith("events") and k in (keys.PILOT_COMMAND, keys.PILOT_PROFILE, keys.GAIT_PERIOD))]
        v = np.concatenate(values) if values else np.empty(0)
        v = v[np.isfinite(v)]
        if len(v):
            out[name] = v
    return out


def plot_recorder_lag(rec: Recording, out_dir: Path) -> str | None:
    groups = recorder_lag_groups(rec)
    if not groups:
        return None
    fig, ax = plt.subplots(figsize=(13, 3.5), layout="constrained")
    for name, v in groups.items():
        v = np.sort(v)
        ax.plot(np.clip(v, 1e-3, None), np.linspace(0, 1, len(v)),
                label=f"{name}: p50 {np.percentile(v, 50):.3g} ms, p99 {np.percentile(v, 99):.3g} ms")
    ax.set_xscale("log")
    ax.set_xlabel("receive time at the recorder − message stamp (ms)")
    ax.set_ylabel("share of messages")
    ax.set_title("recorder lag: how late the recorder (nice +5) got each message; NOT the control loop's latency",
                 fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return _save(fig, out_dir, "recorder_lag.png")


def _holds(rec: Recording) -> list[tuple[str, list[float]]]:
    """Per joint, times at which it was held (setpoint mode `hold`/`off` or the PCB's holding flag)."""
    out = []
    for leg, joint in keys.ALL_JOINTS:
        times: list[float] = []
        sp = rec.get(keys.joint_setpoint(leg, joint))
        if sp is not None:
            times += [t for t, b in zip(sp.t_s, sp.bodies, strict=True) if b.get("mode") in ("hold", "off")]
        st = rec.get(keys.joint_state(leg, joint))
        if st is not None:
            times += [t for t, b in zip(st.t_s, st.bodies, strict=True) if int(b.get("status") or 0) & STATUS_HOLDING]
        if times:
            out.append((f"hold {leg} {joint}", sorted(times)))
    return out


def plot_timeline(rec: Recording, out_dir: Path) -> str | None:
    faults = fault_events(rec)
    holds = _holds(rec)
    cmds = commands(rec)
    if not faults and not holds and not cmds:
        return None
    rows: list[str] = []
    for f in faults:
        label = f"fault {f.get('service')}:{f.get('code')}"
        if label not in rows:
            rows.append(label)
    rows += [label for label, _ in holds]
    height = 1.8 + 0.28 * max(len(rows), 1)
    fig, ax = plt.subplots(figsize=(13, height))
    for f in faults:
        y = rows.index(f"fault {f.get('service')}:{f.get('code')}")
        raised = f.get("active", True)
        ax.plot(f["t"], y, "o" if raised else "x", color=SEVERITY_COLORS.get(f.get("severity"), "gray"),
                ms=5 if raised else 4, mfc="none" if not raised else None)
    for label, times in holds:
        ax.plot(times, [rows.index(label)] * len(times), "|", color="tab:red", ms=8)
    _mark_commands(ax, rec, label=True)
    ax.set_yticks(range(len(rows)), rows, fontsize=7)
    ax.set_ylim(-0.7, max(len(rows), 1) - 0.3 + 0.8)
    ax.set_xlim(0, max(rec.duration_s, 1e-3))
    ax.set_xlabel("time (s)")
    legend = [Line2D([], [], marker="o", ls="", color=c, label=f"fault raised: {s}")
              for s, c in SEVERITY_COLORS.items()]
    legend += [Line2D([], [], marker="x", ls="", color="gray", label="fault cleared"),
               Line2D([], [], marker="|", ls="", color="tab:red", ms=8, label="joint held"),
               Line2D([], [], ls=":", color="tab:green", label="pilot command (mode, speed m/s)")]
    ax.legend(handles=legend, fontsize=7, loc="upper left", bbox_to_anchor=(1.005, 1.0))
    longest = max((len(r) for r in rows), default=10)
    fig.subplots_adjust(left=min(0.45, 0.02 + 0.0068 * longest), right=0.80, bottom=0.6 / height + 0.05,
                        top=1 - 0.35 / height)
    return _save(fig, out_dir, "timeline.png")


# -- summary --------------------------------------------------------------------------------------
def summarize(rec: Recording) -> dict[str, Any]:
    per_key = {}
    for key, s in sorted(rec.series.items()):
        lag = np.array(s.lag_ms)
        lag = lag[np.isfinite(lag)]
        per_key[key] = {
            "messages": len(s.bodies),
            "rate_hz": len(s.bodies) / rec.duration_s if rec.duration_s > 0 else 0.0,
            "gaps": s.gaps, "copies": s.copies, "malformed": s.malformed,
            "recorder_lag_p50_ms": float(np.percentile(lag, 50)) if len(lag) else None,
            "recorder_lag_p99_ms": float(np.percentile(lag, 99)) if len(lag) else None,
        }
    recorder = rec.get(keys.health("recorder"))
    counters = recorder.bodies[-1].get("counters", {}) if recorder else {}
    faults = fault_events(rec)
    fault_counts = collections.Counter(f"{f.get('severity')} {f.get('service')}:{f.get('code')}" for f in faults
                                       if f.get("active", True))
    _t, bridge = bridge_latency(rec)
    loop = {"can_to_phase_ms": _percentiles(loop_latency_ms(rec, keys.ALL_GAIT_PHASES)[1]),
            "can_to_setpoint_computed_ms": _percentiles(loop_latency_ms(rec, keys.ALL_JOINT_SETPOINTS)[1])}
    for name, v in bridge.items():
        v = v[np.isfinite(v)]
        if len(v):
            loop[f"bridge_{name}_ms"] = {"last": float(v[-1]), "max": float(v.max())}
    tracking = {}
    for leg, joint in keys.ALL_JOINTS:
        _t, e = tracking_error(rec, leg, joint)
        if len(e):
            tracking[f"{leg}/{joint}"] = {"n": len(e), "rms_deg": float(np.sqrt(np.mean(e**2))),
                                          "p95_abs_deg": float(np.percentile(np.abs(e), 95)),
                                          "max_abs_deg": float(np.max(np.abs(e)))}
    phase = {}
    for leg in keys.LEGS:
        est = rec.get(keys.gait_phase(leg))
        if est is None:
            continue
        err = phase_error(rec, leg)
        phase[leg] = {"n": len(est.bodies), "valid_share": float(np.mean([bool(b.get("valid")) for b in est.bodies])),
                      "rmse_pct_vs_truth": float(np.sqrt(np.mean(err[1] ** 2))) if err is not None and len(err[1])
                      else None}
    return {
        "files": rec.files,
        "run_id": rec.metadata.get("recording", {}).get("run_id"),
        "start_utc": rec.metadata.get("recording", {}).get("start_utc"),
        "complete": rec.complete,
        "duration_s": rec.duration_s,
        "messages": sum(v["messages"] for v in per_key.values()),
        "keys": per_key,
        "recorder": {k: counters.get(k, 0) for k in ("written", "drops", "lost", "gaps", "malformed", "files")},
        "gaps_seen": sum(v["gaps"] for v in per_key.values()),
        # Where the files lack messages, per publisher, exactly (from seq); empty: nothing missing.
        "seq_gaps": [{"key": g.key, "source": g.source, "first": g.first, "last": g.last, "count": g.count}
                     for g in rec.gaps[:MAX_GAPS_LISTED]],
        "seq_gaps_listed_of": len(rec.gaps),
        "copies": sum(v["copies"] for v in per_key.values()),
        "record_lost": rec.lost,
        "record_unheard": rec.unheard,
        "malformed_seen": sum(v["malformed"] for v in per_key.values()),
        "faults": dict(fault_counts),
        "loop_latency": loop,
        "stalls": service_stalls(rec),
        "tracking_error": tracking,
        "phase": phase,
        "profiles": profiles(rec),
        "commands": commands(rec),
        "models": {k: _json_or_text(v) for k, v in rec.metadata.get("models", {}).items()},
        "software": rec.metadata.get("software", {}),
        "config_sources": rec.metadata.get("config", {}).get("sources"),
    }


def _json_or_text(value: str) -> Any:
    try:
        return json.loads(value)
    except ValueError:
        return value


def _table(header: list[str], rows: list[list[Any]]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3g}"
        return html.escape("—" if v is None else str(v))

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


STYLE = ("<style>body{font-family:sans-serif;margin:2em;max-width:1250px}table{border-collapse:collapse;"
         "font-size:13px;margin:4px 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}"
         "td:first-child{text-align:left}img{max-width:100%;border:1px solid #eee;margin:8px 0}"
         ".note{color:#555;font-size:13px}</style>")


def _models_rows(models: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for kind, m in sorted(models.items()):
        if isinstance(m, dict):
            rows.append([kind, m.get("version"), m.get("created"), str(m.get("sha256", ""))[:12], m.get("file")])
        else:
            rows.append([kind, None, None, None, m])
    return rows


def _header_html(summary: dict[str, Any]) -> list[str]:
    sw, rec = summary["software"], summary["recorder"]
    state = "complete" if summary["complete"] else "TRUNCATED (recover with exo record --recover)"
    completeness = [[name, rec.get(name, 0), EXPLAIN[name]] for name in ("drops", "lost")]
    completeness.append(["gaps", f"{rec.get('gaps', 0)} (this report: {summary['gaps_seen']})", EXPLAIN["gaps"]])
    completeness.append(["malformed", f"{rec.get('malformed', 0)} (this report: {summary['malformed_seen']})",
                         EXPLAIN["malformed"]])
    return [
        f"<p>{html.escape(', '.join(summary['files']))}<br>run {html.escape(str(summary['run_id'] or '—'))}, "
        f"start {html.escape(str(summary['start_utc'] or '—'))}, {summary['duration_s']:.1f} s, "
        f"{summary['messages']} messages, {state}; software {html.escape(sw.get('version', '?'))} @ "
        f"{html.escape(sw.get('git_commit', '?')[:12])}; "
        f"config {html.escape(str(summary['config_sources'] or '—'))}</p>",
        "<h2>Completeness</h2>",
        f"<p class='note'>recorder counters (its last health): written {rec.get('written', 0)}, files "
        f"{rec.get('files', 0)}; this report counts gaps from each publisher's seq and malformed from the "
        "channels.</p>",
        _table(["what", "count", "meaning"], completeness),
        *_gaps_html(summary),
        "<h2>Pilot</h2>",
        _table(["t (s)", "age", "sex", "height (m)", "mass (kg)", "source"],
               [[p["t"], p["age_years"], p["sex"], p["height_m"], p["mass_kg"], p["source"]]
                for p in summary["profiles"]]) if summary["profiles"] else "<p>no profile recorded</p>",
        _table(["t (s)", "command", "speed (m/s)", "source", "repeated"],
               [[c["t"], c["mode"], c["speed_m_s"], c["source"], c["repeats"]] for c in summary["commands"]])
        if summary["commands"] else "<p>no pilot command recorded</p>",
        "<h2>Models</h2>",
        _table(["model", "format", "created", "sha256", "file"], _models_rows(summary["models"]))
        if summary["models"] else "<p>not recorded</p>",
    ]


def _gaps_html(summary: dict[str, Any]) -> list[str]:
    """Whether every publisher's seq is complete across the files, else exactly where it is not."""
    lost = summary["record_lost"]
    out = [f"<p class='note'>{summary['copies']} messages written twice (a restarted recorder fetched them "
           "again from the publishers' caches) are counted once.</p>"]
    if lost:
        out.append(_table(["key", "lost in the recorder (record_lost metadata)"], [[k, n] for k, n in lost.items()]))
    if summary["record_unheard"]:
        out.append("<p class='note'><b>The recorder finished without the last words of "
                   f"{html.escape(', '.join(summary['record_unheard']))}</b> (record_unheard metadata): their final "
                   "health, and what they sent just before it, may be missing.</p>")
    if not summary["seq_gaps"]:
        out.append("<p><b>No gap in any publisher's seq</b> from its first recorded message to its last: nothing "
                   "is missing in between.</p>")
        return out
    rows = [[g["key"], g["source"], g["first"], g["last"], g["count"]] for g in summary["seq_gaps"]]
    more = summary["seq_gaps_listed_of"] - len(rows)
    return [*out, "<p><b>Missing messages</b> (seq ranges per publisher):</p>",
            _table(["key", "source", "first seq missing", "last seq missing", "count"], rows),
            f"<p class='note'>… and {more} more gaps (see --json)</p>" if more > 0 else ""]


def _results_html(summary: dict[str, Any]) -> list[str]:
    loop = summary["loop_latency"]
    loop_rows = [[name.removesuffix("_ms").replace("_", " "), v.get("n"), v.get("p50"), v.get("p99"), v.get("max")]
                 for name, v in loop.items() if "p50" in v]
    bridge_rows = [[name.removeprefix("bridge_").removesuffix("_ms").replace("_", " "), v["last"], v["max"]]
                   for name, v in loop.items() if "last" in v]
    return [
        "<h2>Control loop</h2>",
        "<p class='note'>latency from the services' own stamps: the CAN frame's arrival at the host "
        "(<code>input_stamp_ns</code>) to the phase estimate / setpoint being computed; the bridge measures "
        "CAN in → setpoint on the bus itself (its health: p50/p99 over its recent window).</p>",
        _table(["latency (ms)", "n", "p50", "p99", "max"], loop_rows),
        _table(["bridge (ms)", "last", "max over the run"], bridge_rows) if bridge_rows else "",
        _table(["tracking error (deg)", "n", "RMS", "p95 |e|", "max |e|"],
               [[k, v["n"], v["rms_deg"], v["p95_abs_deg"], v["max_abs_deg"]]
                for k, v in summary["tracking_error"].items()]) if summary["tracking_error"] else "",
        _table(["phase", "estimates", "valid share", "RMSE vs truth (% cycle)"],
               [[leg, v["n"], v["valid_share"], v["rmse_pct_vs_truth"]] for leg, v in summary["phase"].items()])
        if summary["phase"] else "",
        _table(["stalls (a tick >= 10 ms late; a service's start-up is one)", "count", "total (ms)",
                "longest (ms)", "longest at (s)"],
               [[k, v["count"], v["total_ms"], v["longest_ms"], v["longest_at_s"]]
                for k, v in summary["stalls"].items()]) if summary["stalls"] else
        "<p class='note'>no service reported a stall (a tick &ge; 10 ms late)</p>",
        "<h2>Faults</h2>",
        _table(["fault (raised)", "count"], [[k, v] for k, v in sorted(summary["faults"].items())])
        if summary["faults"] else "<p>none</p>",
    ]


def _window_faults(summary: dict[str, Any], plot: str) -> str:
    """Under a zoomed window: the faults raised in it (the plot marks them with lines)."""
    if not plot.startswith("window"):
        return ""
    faults = summary["windows"][int(plot.removeprefix("window").removesuffix(".png"))]["faults"]
    rows = [[f["t"], f["severity"], f"{f['service']}:{f['code']}", " ".join(x for x in (f["leg"], f["joint"]) if x),
             f["message"]] for f in faults[:12]]
    more = f"<p class='note'>… and {len(faults) - 12} more</p>" if len(faults) > 12 else ""
    return _table(["t (s)", "severity", "fault", "where", "message"], rows) + more if rows else ""


def write_html(summary: dict[str, Any], plots: list[tuple[str, str]], out_dir: Path) -> Path:
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>exo-hlc run report</title>{STYLE}</head><body>",
        "<h1>exo-hlc run report</h1>",
        *_header_html(summary),
        *_results_html(summary),
        "<h2>Plots</h2>",
        *(f"<h3>{html.escape(title)}</h3><img src='{html.escape(p)}' alt='{html.escape(title)}'>"
          + _window_faults(summary, p) for p, title in plots),
        "<h2>Keys</h2>",
        "<p class='note'>recorder lag = receive time at the recorder − the message's stamp: how far behind the "
        "recorder was, not the loop's latency (see Control loop).</p>",
        _table(["key", "messages", "rate (Hz)", "gaps", "copies", "malformed", "recorder lag p50 (ms)",
                "recorder lag p99 (ms)"],
               [[k, v["messages"], v["rate_hz"], v["gaps"], v["copies"], v["malformed"], v["recorder_lag_p50_ms"],
                 v["recorder_lag_p99_ms"]] for k, v in summary["keys"].items()]),
        "</body></html>",
    ]
    path = out_dir / "index.html"
    path.write_text("\n".join(parts))
    return path


OVERVIEW = ((plot_joints, "joint angles (whole run)"), (plot_tracking, "tracking error"),
            (plot_phase, "phase: valid share and error"), (plot_period, "gait period"),
            (plot_trajectories, "trajectory updates"), (plot_latency, "control-loop latency"),
            (plot_timeline, "faults, holds, pilot commands"), (plot_recorder_lag, "recorder lag"))


def report_run(paths: Iterable[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """Write `index.html` and the PNG plots of ONE run into `out_dir`; returns the summary (plus `plots`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = load_recording(paths)
    plots = [(name, title) for plot, title in OVERVIEW if (name := plot(rec, out_dir)) is not None]
    wins = windows(rec)
    for i, (title, t0, t1) in enumerate(wins):
        name = plot_window(rec, out_dir, i, title, t0, t1)
        if name is not None:
            plots.append((name, f"window: {title} ({t0:.1f}–{t1:.1f} s)"))
    summary = summarize(rec)
    faults = fault_events(rec)
    summary["windows"] = [{"title": t, "from_s": a, "to_s": b,
                           "faults": [{k: f.get(k) for k in ("t", "severity", "service", "code", "leg", "joint",
                                                             "message")}
                                      for f in faults if a <= f["t"] <= b and f.get("active", True)]}
                          for t, a, b in wins]
    summary["plots"] = [p for p, _ in plots]
    summary["index"] = str(write_html(summary, plots, out_dir))
    return summary


def report(paths: Iterable[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """One report per run (`group_runs`). A single run: its summary, report in `out_dir`. Several:
    each in `out_dir/<run>/`, an index page in `out_dir`; returns `{"runs": [...], "index": ...}`."""
    out_dir = Path(out_dir)
    runs = group_runs(paths)
    if not runs:
        raise ValueError("no recording given")
    if len(runs) == 1:
        return report_run(runs[0].files, out_dir)
    summaries = [{**report_run(run.files, out_dir / run.label), "label": run.label} for run in runs]
    rows = "".join(
        f"<tr><td><a href='{html.escape(s['label'])}/index.html'>{html.escape(s['label'])}</a></td>"
        f"<td>{html.escape(str(s['start_utc']))}</td><td>{s['duration_s']:.1f}</td><td>{len(s['files'])}</td>"
        f"<td>{s['messages']}</td><td>{sum(s['faults'].values())}</td>"
        f"<td>{'yes' if s['complete'] else 'TRUNCATED'}</td></tr>" for s in summaries)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>exo-hlc runs</title>{STYLE}</head><body>"
            f"<h1>exo-hlc: {len(summaries)} runs</h1><p class='note'>the files given belong to {len(summaries)} "
            "different runs (run id in each file's metadata): one report each.</p><table><tr><th>run</th>"
            "<th>start (UTC)</th><th>duration (s)</th><th>files</th><th>messages</th><th>faults raised</th>"
            f"<th>complete</th></tr>{rows}</table></body></html>")
    index = out_dir / "index.html"
    out_dir.mkdir(parents=True, exist_ok=True)
    index.write_text(page)
    return {"runs": summaries, "index": str(index)}
