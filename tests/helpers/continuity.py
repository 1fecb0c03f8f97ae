"""Is the setpoint stream in a recording continuous? (issues 22, 26)

Two different things, told apart: the trajectory never jumps (each setpoint is within the joint's
velocity limit of the one before, over the time between their stamps, also across holds, releases
and pauses), and the stream never pauses (a stall of the control process: then the bridge's
per-frame step bound, `bridge_can.safety.step_bound_rad`, limits a step that is the stall's doing,
not the trajectory's). A test asserts the first always and reports the second.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import pairwise
from typing import Any

from bridge_can.safety import step_window_s
from shared.config import Config

TOLERANCE_RAD = math.radians(0.05)  # float noise and the hold latch's rounding
# A setpoint carries the time its core computed it for (shared/service.py), so the stamps' spacing is
# the spacing the trajectory meant. Allowed: the velocity limit over it plus this much headroom (a
# 27 deg step, issue 22, is 40 ms at 600 deg/s).
JITTER_S = 0.010


def setpoint_streams(messages: Iterable[Any]) -> dict[tuple[str, str], list[dict]]:
    """The trajectory service's setpoints per joint, in stamp order (others' are not its doing), each
    with its arrival at the recorder where the message has one (`log_time_ns`, wall clock; else None)."""
    streams: dict[tuple[str, str], list[dict]] = {}
    for m in messages:
        if m.key.startswith("exo/joint/") and m.key.endswith("/setpoint"):
            try:
                s = json.loads(m.data)
                if s["source"] == "trajectory" and isinstance(s["position_rad"], float):
                    s["log_time_ns"] = getattr(m, "log_time_ns", None)
                    streams.setdefault((s["leg"], s["joint"]), []).append(s)
            except (ValueError, KeyError, TypeError):
                continue  # injected garbage (drills) is not the trajectory's
    for stream in streams.values():
        stream.sort(key=lambda s: s["stamp_ns"])
    return streams


@dataclass(frozen=True)
class Jump:
    leg: str
    joint: str
    step_rad: float
    dt_s: float
    stamp_ns: int  # of the setpoint after the jump
    modes: tuple[str, str]
    sequence: tuple[int, int]  # the two setpoints' seq: a gap or a reset tells a restart apart

    def __str__(self) -> str:
        return (f"{self.leg} {self.joint}: {math.degrees(self.step_rad):.2f} deg in {self.dt_s * 1e3:.1f} ms "
                f"({self.modes[0]} -> {self.modes[1]}, seq {self.sequence[0]} -> {self.sequence[1]}, "
                f"t={self.stamp_ns})")


WATCHDOG_S = 0.010  # the bridge notices a setpoint timeout at its next watchdog tick


def jumps(messages: Iterable[Any], cfg: Config) -> list[Jump]:
    """Setpoints further from the previous one than the joint's velocity limit allows (+ JITTER_S).
    Not across a pause longer than the bridge's setpoint timeout: the bridge held the joint where it
    was meanwhile, and the stream resumes from there, not from its last setpoint (by design:
    `TrajectoryCore._expire_command`, `resumed_after_timeout`; test_trajectory_core checks the
    resume against the held joint). A CAN delay drill once paused a hip 99 ms mid-swing: the resume
    was 48 deg from the last setpoint and at the held position. Within the watchdog tick after the
    timeout the bridge may not have held yet: a resume there must be at the joint's measured position
    (a drill: a 52 ms pause, the hip held by a CAN fault 28 deg from its last setpoint, the hold
    re-latched on it to 0.02 deg)."""
    messages = list(messages)
    found = []
    timeout_s = cfg.bridge.setpoint_timeout_ms / 1e3
    measured = state_streams(messages)
    for (leg, joint), stream in setpoint_streams(messages).items():
        vmax = cfg.limits(joint).velocity_max
        states = measured.get((leg, joint), ([], []))
        for a, b in pairwise(stream):
            dt = (b["stamp_ns"] - a["stamp_ns"]) / 1e9
            if dt > timeout_s + WATCHDOG_S:
                continue
            if dt > timeout_s and _at_measured(states, b):
                continue
            step = abs(b["position_rad"] - a["position_rad"])
            if step > vmax * (dt + JITTER_S) + TOLERANCE_RAD:
                found.append(Jump(leg, joint, step, dt, b["stamp_ns"], (a["mode"], b["mode"]), (a["seq"], b["seq"])))
    return found


def state_streams(messages: Iterable[Any]) -> dict[tuple[str, str], tuple[list[int], list[float]]]:
    """Per joint, the bridge's states as (stamps, positions), in stamp order."""
    pairs: dict[tuple[str, str], list[tuple[int, float]]] = {}
    for m in messages:
        if m.key.startswith("exo/joint/") and m.key.endswith("/state"):
            with contextlib.suppress(ValueError, KeyError, TypeError):
                s = json.loads(m.data)
                if isinstance(s["position_rad"], float) and isinstance(s["stamp_ns"], int):
                    pairs.setdefault((s["leg"], s["joint"]), []).append((s["stamp_ns"], s["position_rad"]))
    return {k: ([t for t, _p in sorted(v)], [p for _t, p in sorted(v)]) for k, v in pairs.items()}


HELD_AT_RAD = math.radians(0.5)  # a hold latched on the measured position (the bridge's rounding)


def _at_measured(states: tuple[list[int], list[float]], setpoint: dict) -> bool:
    """Whether `setpoint` is where the joint was last measured before it was computed."""
    stamps, positions = states
    i = bisect.bisect_right(stamps, setpoint["stamp_ns"]) - 1
    return i >= 0 and abs(positions[i] - setpoint["position_rad"]) <= HELD_AT_RAD


STREAM_END_S = 0.1  # a longer gap is the stream ending (e-stop, a restart), not a stall


def stalls(messages: Iterable[Any], cfg: Config) -> int:
    """Gaps in a joint's running stream longer than the bridge's step window at the configured
    setpoint rate (and not its end)."""
    window_ns = step_window_s(cfg.rates.control_hz) * 1e9
    count = 0
    for stream in setpoint_streams(messages).values():
        stamps = [s["stamp_ns"] for s in stream]
        count += sum(1 for a, b in pairwise(stamps)
                     if window_ns < b - a <= STREAM_END_S * 1e9)
    return count


def stall_windows(messages: Iterable[Any]) -> list[tuple[int, int]]:
    """Every window (from, to) in CLOCK_MONOTONIC ns in which a process reported it could not run
    (`Health.stalls_ns`: the services' ticks and the bridge's watchdog)."""
    windows = []
    for m in messages:
        if m.key.startswith("exo/health/"):
            with contextlib.suppress(ValueError, KeyError, TypeError):
                windows += [(int(a), int(b)) for a, b in json.loads(m.data).get("stalls_ns", [])]
    return windows


def unexplained_timeouts(messages: list[Any], cfg: Config, wall_offset_ns: int | None,
                         slack_s: float = 0.05) -> list[dict]:
    """The bridge's `setpoint_timeout` faults that nothing on the machine explains: within the
    timeout (+ slack) before the fault, no process reported a stall, the joint's setpoint stream did
    not pause (a gap of half the timeout between stamps), and setpoints reached the recorder fresh
    enough for the bridge to take them (`bridge.setpoint_max_age_ms`). A loaded machine may hold a
    joint; a correct loop never does. `wall_offset_ns`: the recording's wall-minus-monotonic offset
    (log times are wall clock); None (or messages without log times): arrivals are taken as the stamps."""
    bridge = cfg.bridge
    timeout_ns, max_age_ns = (bridge.setpoint_timeout_ms / 1e3 + slack_s) * 1e9, bridge.setpoint_max_age_ms * 1e6
    windows = stall_windows(messages)
    # (stamp, arrival at the recorder on the monotonic clock) per joint
    def arrival(s: dict) -> int:
        if wall_offset_ns is None or s["log_time_ns"] is None:
            return s["stamp_ns"]
        return s["log_time_ns"] - wall_offset_ns

    streams = {lj: [(s["stamp_ns"], arrival(s)) for s in stream] for lj, stream in setpoint_streams(messages).items()}
    found = []
    for m in messages:
        if m.key != "exo/fault":
            continue
        f = json.loads(m.data)
        if f["code"] != "setpoint_timeout" or not f["active"]:
            continue
        start, end = f["stamp_ns"] - timeout_ns, f["stamp_ns"]
        if any(a < end and b > start for a, b in windows):
            continue
        stream = streams.get((f["leg"], f["joint"]), [])
        paused = any(b - a >= timeout_ns / 2 and a < end and b > start for (a, _), (b, _) in pairwise(stream))
        fresh = [r for s, r in stream if start < r <= end and r - s <= max_age_ns]
        if not paused and fresh:
            found.append(f)
    return found


# Faults a loaded machine raises when a process cannot run in time: late setpoints (stale, step-limited
# after a gap, timed out) and silent PCBs (the simulator's own stall).
LOAD_FAULTS = ("setpoint_stale", "setpoint_step_limited", "setpoint_timeout", "pcb_silent")


def unexplained_load_faults(messages: list[Any], before_s: float = 0.25, after_s: float = 0.05) -> list[dict]:
    """The LOAD_FAULTS raised where no process reported a stall from `before_s` before the fault to
    `after_s` after it: what the recording itself does not excuse (issue 38: a stall explains a late
    setpoint, a wider margin does not)."""
    windows = stall_windows(messages)
    found = []
    for m in messages:
        if m.key != "exo/fault":
            continue
        f = json.loads(m.data)
        if f["code"] not in LOAD_FAULTS or not f["active"]:
            continue
        start, end = f["stamp_ns"] - before_s * 1e9, f["stamp_ns"] + after_s * 1e9
        if not any(a < end and b > start for a, b in windows):
            found.append(f)
    return found


def phase_interruptions(messages: list[Any], leg: str, t_from_ns: int, t_to_ns: int) -> list[int]:
    """When (stamp, ns) the leg's phase estimate became invalid again after its first lock, between
    two times of the recording (log times). A held joint stops; a still leg is standing to the phase
    estimator, which then locks again only after a period of walking: on a loaded machine one
    50 ms hold costs a cycle or two of the count."""
    phases = [json.loads(m.data) for m in messages
              if m.key == f"exo/gait/{leg}/phase" and t_from_ns < m.log_time_ns < t_to_ns]
    out, locked, was_valid = [], False, False
    for p in phases:
        if p["valid"]:
            locked = True
        elif locked and was_valid:
            out.append(p["stamp_ns"])
        was_valid = p["valid"]
    return out


def stall_near(messages: list[Any], stamp_ns: int, before_s: float = 0.25, after_s: float = 0.05) -> bool:
    """Whether a process reported a stall (`Health.stalls_ns`) from `before_s` before `stamp_ns` to
    `after_s` after it: e.g. the phase service's 20 Hz tick, run before the samples that waited out
    the stall, says "no knee for 50 ms" once, and the next sample is valid again."""
    start, end = stamp_ns - before_s * 1e9, stamp_ns + after_s * 1e9
    return any(a < end and b > start for a, b in stall_windows(messages))


def load_explains(messages: list[Any], stamp_ns: int, before_s: float = 1.0) -> bool:
    """Whether the machine's load explains what happened at `stamp_ns`: within `before_s` before it
    the bridge raised a LOAD_FAULT (a held or late setpoint) that a process's recorded stall explains."""
    windows = stall_windows(messages)
    for m in messages:
        if m.key != "exo/fault":
            continue
        f = json.loads(m.data)
        near = f["code"] in LOAD_FAULTS and f["active"] and stamp_ns - before_s * 1e9 <= f["stamp_ns"] <= stamp_ns
        if near and any(a < f["stamp_ns"] + 0.05e9 and b > f["stamp_ns"] - 0.25e9 for a, b in windows):
            return True
    return False
