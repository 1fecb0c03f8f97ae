"""Zero offsets of the joint encoders against the models' convention, from a standing pose.

The models (phase, period, trajectory) work in the convention of their training data; an encoder
reads the same joint plus a constant zero offset (another mechanical zero, strap fit, the reference of
the hip's frame). Standing upright the joints are at `REFERENCE_POSE_DEG` in the models' convention,
so the offset of a joint is its encoder reading standing minus that reference:

    encoder = model + offset          (the bridge converts at its boundary, bridge_can/bridge.py)

`estimate` takes encoder samples (decoded state frames: live from `exo/can/rx`, or from a recording)
and finds the longest span in which every joint is still; it refuses, with one line saying why, what
is not a standing calibration (docs/calibration.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from bridge_can import protocol
from bridge_can.protocol import FrameError, FrameKind
from shared.config import Config
from shared.errors import ExoError
from shared.keys import ALL_JOINTS
from shared.messages import RawCanFrame
from shared.pilot_state import CALIBRATION_JOINTS
from shared.pose import REFERENCE_POSE_DEG

BIN_S = 0.1  # stillness is judged per bin of this length ...
MIN_STANDING_S = 1.0  # ... over a run of bins at least this long ...
MIN_SAMPLES = 50  # ... holding at least this many samples of every joint
MAX_SPREAD_DEG = 2.0  # a joint that drifts more than this within the span is not standing still


class CalibrationError(ExoError, ValueError):
    """A refused calibration: one line, what and why."""


@dataclass
class Series:
    """One joint's encoder samples: seconds, radians, radians per second."""

    t_s: list[float] = field(default_factory=list)
    position_rad: list[float] = field(default_factory=list)
    velocity_rad_s: list[float] = field(default_factory=list)

    def add(self, t_s: float, position_rad: float, velocity_rad_s: float) -> None:
        self.t_s.append(t_s)
        self.position_rad.append(position_rad)
        self.velocity_rad_s.append(velocity_rad_s)


@dataclass
class Estimate:
    zero_offset_deg: dict[str, float]
    standing_deg: dict[str, float]  # encoder readings standing (span medians)
    span_s: tuple[float, float]  # where the standing span lies, on the samples' clock
    samples: int  # fewest samples of one joint in the span


def reference_deg(name: str) -> float:
    """The reference of a calibration joint name (e.g. `left_knee_flexion`)."""
    return REFERENCE_POSE_DEG[name.split("_", 1)[1]]


def series_from_frames(frames: Iterable[RawCanFrame], cfg: Config) -> dict[str, Series]:
    """Every decodable state frame among `frames`, per calibration joint name (e.g. `left_knee_flexion`)."""
    names = {cfg.node_id(leg, joint): f"{leg}_{joint}" for leg, joint in ALL_JOINTS}
    out = {name: Series() for name in CALIBRATION_JOINTS}
    for f in frames:
        found = protocol.classify(f.arbitration_id)
        if f.is_error or found is None or found[0] is not FrameKind.STATE or found[1] not in names:
            continue
        try:
            frame = protocol.decode(protocol.from_raw(f))
        except (FrameError, ValueError):
            continue
        out[names[frame.node]].add(f.t_ns / 1e9, frame.signals["position"], frame.signals["velocity"])
    return out


def _still_bins(series: dict[str, Series], t0: float, n_bins: int, rest_rad_s: float) -> np.ndarray:
    """(bins,) whether every joint has samples in the bin and moves slower than `rest_rad_s` (RMS)."""
    still = np.ones(n_bins, dtype=bool)
    for s in series.values():
        idx = np.minimum(((np.asarray(s.t_s) - t0) / BIN_S).astype(int), n_bins - 1)
        vel2 = np.bincount(idx, np.square(s.velocity_rad_s), n_bins)
        count = np.bincount(idx, minlength=n_bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            still &= (count > 0) & (np.sqrt(vel2 / np.maximum(count, 1)) < rest_rad_s)
    return still


def _longest_run(flags: np.ndarray) -> tuple[int, int]:
    """[start, end) of the longest run of True (0, 0 when none)."""
    best, start = (0, 0), None
    for i, flag in enumerate([*flags.tolist(), False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            best = max(best, (start, i), key=lambda r: r[1] - r[0])
            start = None
    return best


def _check_inputs(series: dict[str, Series]) -> None:
    for name in CALIBRATION_JOINTS:
        s = series.get(name, Series())
        if len(s.t_s) < MIN_SAMPLES:
            raise CalibrationError(f"too few samples: {name} has {len(s.t_s)} state frames, at least {MIN_SAMPLES} "
                                   f"in {MIN_STANDING_S:g} s of standing needed")
        if not (np.isfinite(s.t_s).all() and np.isfinite(s.position_rad).all()
                and np.isfinite(s.velocity_rad_s).all()):
            raise CalibrationError(f"non-finite encoder values: {name}")


def standing_span(series: dict[str, Series], rest_deg_s: float) -> tuple[float, float]:
    """The longest span (seconds) in which every joint is still; CalibrationError when none is long enough."""
    _check_inputs(series)
    t0 = min(s.t_s[0] for s in series.values() if s.t_s)
    t1 = max(s.t_s[-1] for s in series.values() if s.t_s)
    n_bins = max(1, math.ceil((t1 - t0) / BIN_S))
    start, end = _longest_run(_still_bins(series, t0, n_bins, math.radians(rest_deg_s)))
    if (end - start) * BIN_S < MIN_STANDING_S - 1e-9:
        fastest = max(series, key=lambda n: float(np.sqrt(np.mean(np.square(series[n].velocity_rad_s)))))
        rms = math.degrees(float(np.sqrt(np.mean(np.square(series[fastest].velocity_rad_s)))))
        raise CalibrationError(f"joints moving: no {MIN_STANDING_S:g} s in which every joint is slower than "
                               f"{rest_deg_s:g} deg/s (phase.min_motion_deg_s); the longest is "
                               f"{(end - start) * BIN_S:.1f} s; fastest {fastest} {rms:.1f} deg/s RMS")
    return t0 + start * BIN_S, t0 + end * BIN_S


def estimate(series: dict[str, Series], cfg: Config) -> Estimate:
    """The zero offsets from the longest standing span of `series`; CalibrationError when implausible."""
    lo, hi = standing_span(series, cfg.phase.min_motion_deg_s)
    offsets, standing, fewest = {}, {}, None
    for name in CALIBRATION_JOINTS:
        s = series[name]
        t = np.asarray(s.t_s)
        pos = np.degrees(np.asarray(s.position_rad)[(t >= lo) & (t <= hi)])
        if len(pos) < MIN_SAMPLES:
            raise CalibrationError(f"too few samples: {name} has {len(pos)} state frames in the standing span "
                                   f"({hi - lo:.1f} s), at least {MIN_SAMPLES} needed")
        spread = float(pos.max() - pos.min())
        if spread > MAX_SPREAD_DEG:
            raise CalibrationError(f"joints moving: {name} drifts {spread:.1f} deg within the standing span "
                                   f"(at most {MAX_SPREAD_DEG:g} deg)")
        standing[name] = float(np.median(pos))
        offsets[name] = standing[name] - reference_deg(name)
        fewest = len(pos) if fewest is None else min(fewest, len(pos))
    bound = cfg.pilot.calibration_max_deg
    worst = max(offsets, key=lambda n: abs(offsets[n]))
    if abs(offsets[worst]) > bound:
        raise CalibrationError(f"offset beyond the bound: {worst} reads {standing[worst]:+.1f} deg standing, "
                               f"{offsets[worst]:+.1f} deg from the upright reference {reference_deg(worst):+.1f} "
                               f"deg, more than ±{bound:g} deg (pilot.calibration_max_deg): not standing upright, or "
                               "an encoder zero to fix mechanically")
    return Estimate({n: round(v, 3) for n, v in offsets.items()}, standing, (lo, hi), fewest or 0)
