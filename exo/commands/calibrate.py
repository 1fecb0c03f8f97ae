"""`exo calibrate`: the joint encoders' zero offsets from the pilot standing upright, stored with the pilot.

    exo calibrate                     # the live bus: 2 s of raw state frames (exo/can/rx) while `exo up` runs
    exo calibrate --from REC.mcap     # a recording's standing span before its first walk command
    exo calibrate --dry-run           # estimate and print, store nothing

The offsets are saved in `pilot.state_file` ([calibration]); the bridge applies them from its next
start (docs/calibration.md). A refusal is one line, exit 2, and stores nothing.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

LIVE_S = 2.0
RECORDED_MAX_S = 60.0  # of a recording, the standing span is sought in its first minute before a walk


# Beyond the exit statuses every command shares (exo/cli.py: EXIT_STATUS); README agrees (a test checks).
EXIT_STATUS = {1: "no router reachable"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="zero offsets of the joint encoders from a standing pose, stored with the "
                                         "pilot (applied by the bridge from its next start)")
    p.add_argument("--from", dest="recording", metavar="REC.mcap",
                   help="take the standing span of a recording (before its first walk command) instead of the live bus")
    p.add_argument("--duration", type=float, default=LIVE_S,
                   help=f"seconds of the live bus to take (default {LIVE_S:g})")
    p.add_argument("--dry-run", action="store_true", help="estimate and print; store nothing")
    p.set_defaults(func=run)


def _refused(exc: Exception) -> Exception:
    from exo.boundary import UserError

    return UserError(f"refused: {exc}")


def live_frames(cfg: Any, duration_s: float) -> list:
    """Raw frames from exo/can/rx for `duration_s`; CalibrationError where the loop walks or has walked
    (a stand holds the pose it stopped in, which is no upright stance)."""
    from bridge_can.calibration import CalibrationError
    from exo.commands.pilot import connect
    from shared import keys

    frames: list = []
    walked: list[int] = []
    lock = threading.Lock()

    def on_frames(msg: Any, _key: str) -> None:
        with lock:
            frames.extend(msg.frames)

    with connect(cfg, "calibrate") as node:
        for _key, cmd in node.latest(keys.PILOT_COMMAND):
            if cmd.mode == "walk":
                raise CalibrationError(f"the loop is walking ({keys.PILOT_COMMAND} mode=walk from {cmd.source}): "
                                       "stand upright, still, before any walk")
        node.subscribe(keys.health("trajectory"), lambda m, _k: walked.append(m.counters.get("mode:walk", 0)))
        node.subscribe(keys.CAN_RX, on_frames)
        time.sleep(duration_s)
    if any(walked):
        raise CalibrationError("the loop has walked since it started (trajectory counter mode:walk): a stand holds "
                               "the pose it stopped in, not an upright one; restart `exo up`, calibrate before walking")
    if not frames:
        raise CalibrationError(f"no raw CAN frames on {keys.CAN_RX} in {duration_s:g} s (is the bridge running?)")
    return frames


def recorded_frames(path: Path) -> list:
    """Raw frames of exo/can/rx recorded before the first walk command (at most the first
    RECORDED_MAX_S of them); CalibrationError where there are none. Two streaming passes: a long
    recording is never held in memory."""
    from bridge_can.calibration import CalibrationError
    from recorder.reader import scan
    from shared import keys
    from shared.messages import CanFrames, PayloadError, WalkCommand, decode

    walks = [m.log_time for ch, m in scan(path) if ch.topic == keys.PILOT_COMMAND
             and _mode(WalkCommand, m.data) == "walk"]
    until = min(walks, default=math.inf)
    frames: list = []
    first: int | None = None
    for ch, m in scan(path):
        if first is not None and m.log_time > first + (RECORDED_MAX_S + 5.0) * 1e9:
            break  # file order is log order within seconds
        if ch.topic != keys.CAN_RX or m.log_time >= until:
            continue
        first = m.log_time if first is None else first
        if m.log_time - first <= RECORDED_MAX_S * 1e9:
            try:
                frames.extend(decode(CanFrames, m.data).frames)
            except PayloadError:
                continue
    if not frames:
        where = " before its first walk command" if walks else ""
        raise CalibrationError(f"no raw CAN frames ({keys.CAN_RX}) in the recording{where}")
    return frames


def _mode(cls: type, data: bytes) -> str | None:
    from shared.messages import PayloadError, decode

    try:
        return decode(cls, data).mode
    except PayloadError:
        return None


def run(args: argparse.Namespace) -> int:
    from exo.boundary import UserError, output_file, recordings
    from exo.cli import config_from_args
    from shared.pilot_state import state_path

    cfg = config_from_args(args)
    if not (math.isfinite(args.duration) and 0.5 <= args.duration <= 60.0):
        raise UserError(f"--duration must be 0.5..60 s, got {args.duration}")
    path = recordings([args.recording])[0] if args.recording else None
    if not args.dry_run:
        output_file(state_path(cfg), "pilot.state_file")
    from bridge_can.calibration import CalibrationError, estimate, reference_deg, series_from_frames
    from exo.commands.pilot import NoRouterError

    try:
        frames = recorded_frames(path) if path else live_frames(cfg, args.duration)
        result = estimate(series_from_frames(frames, cfg), cfg)
    except CalibrationError as exc:
        raise _refused(exc) from exc
    except NoRouterError as exc:
        print(f"exo calibrate: {exc}", file=sys.stderr)
        return 1
    lo, hi = result.span_s
    print(f"calibration from {path or 'the live bus'}: standing {hi - lo:.1f} s, {result.samples} samples per joint")
    for name, offset in result.zero_offset_deg.items():
        print(f"  {name:<21} zero offset {offset:+7.2f} deg  (reads {result.standing_deg[name]:+6.2f} standing, "
              f"upright reference {reference_deg(name):+5.2f})")
    if args.dry_run:
        print("dry run: nothing stored")
        return 0
    return _store(cfg, result, str(path) if path else "live")


def _store(cfg: Any, result: Any, source: str) -> int:
    from shared.pilot_state import write_calibration

    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    saved = write_calibration(cfg, {"zero_offset_deg": result.zero_offset_deg, "source": source,
                                    "calibrated_at": stamp})
    print(f"saved to {saved}; the bridge applies it from its next start (restart `exo up`)")
    return 0
