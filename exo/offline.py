"""`exo replay FILE.mcap --offline --models DIR --out NEW.mcap`: re-run phase, period and trajectory on
a recording's inputs, with other models, deterministically and as fast as the CPU allows; and the
bridge's core on the recorded CAN frames and setpoints (`bridge_pass`, unless `--no-bridge`).

The three cores run in ONE event loop ordered by time (a priority queue): recorded inputs, each
core's ticks at its `tick_hz`, and every core's outputs, which are fed back at once to every core
that consumes them (phase → period and trajectory, period → trajectory), as Zenoh does online.
Recorded messages that the re-run services themselves published are left out: the re-run replaces
them. With one core, the loop does exactly what `shared.service.drive_offline` does (ticks at a
time come before a message at that time).

Faithful to the live run (`delivery_times`): times are CLOCK_MONOTONIC like the messages'
`stamp_ns`, and a recorded input reaches the cores when the live services had it, not when the
recorder did (the recorder is nice +5 and lags by up to seconds on a loaded machine, which made
every input look stale). Where a live service could not run at all (its health messages'
`stalls_ns`), its core is held still over the same window (`run_cores`). A joint sample that the
live phase service turned into an estimate arrives at that estimate's `stamp_ns` (its
`input_stamp_ns` names the sample), so the phase core
sees exactly the age it saw live; every other input arrives at its own `stamp_ns`. The cores run on
the recording's own configuration (its `config` metadata) and start with the recording's pilot
(`recorded_config`), never the local user's pilot state file; the profiles and the walk commands
then come from the recording at their times. Each core runs over its live service's span
(`live_spans`).

The new file holds the re-run outputs (headers: source = core name, seq per key, stamp_ns = the
time the core produced it; log time = that time on the recording's wall clock, so it lines up with
the original file in Foxglove).
"""

from __future__ import annotations

import bisect
import collections
import heapq
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from tqdm import tqdm

from bridge_can import protocol
from bridge_can.core import calibration_offsets
from bridge_can.offline import OfflineBridge, one_per_frame
from recorder.reader import ScanResult, SeqCheck, metadata_dict, scan, wall_minus_monotonic_ns
from recorder.recorder import model_versions
from recorder.writer import RecordingWriter
from shared import keys, processes
from shared.config import Config
from shared.errors import ExoError
from shared.keys import matches
from shared.messages import (
    GaitPeriod,
    GaitPhase,
    Health,
    JointState,
    Message,
    PayloadError,
    decode,
    encode,
    message_type,
)
from shared.pilot_state import PilotStateError, validate_profile
from shared.service import Output, ServiceCore

# Event kinds, in the order they run when they fall on the same nanosecond: what a stalled core
# missed comes first (it was waiting), then ticks, then inputs.
_DEFERRED, _TICK, _INPUT = 0, 1, 2
# The offline cores read no pilot state file: the pilot comes from the recording (module docstring).
NO_PILOT_STATE = "/nonexistent/exo-offline/pilot.toml"


class OfflineError(ExoError, RuntimeError):
    pass


def build_cores(cfg: Config, model_dir: Path) -> list[ServiceCore]:
    """The model services' cores (shared/processes.py) on the models of `model_dir` (a clear error if one
    cannot load). Their table order breaks ties between events at the same instant."""
    cores = []
    for service in processes.model_services():
        try:
            core_class = service.core_class()
        except ImportError as exc:
            raise OfflineError(f"{service.core} is not available: {exc}") from exc
        try:
            cores.append(core_class(cfg, model_dir))
        except RuntimeError as exc:  # ModelLoadError and friends
            raise OfflineError(f"cannot load {core_class.__name__} from {model_dir}: {exc}") from exc
    return cores


@dataclass
class Recorded:
    t_ns: int  # CLOCK_MONOTONIC of reception
    key: str
    data: bytes
    msg: Message | None  # decoded, for keys of the contract


@dataclass
class KeyComparison:
    key: str
    recorded: int
    rerun: int
    metric: str | None = None  # what `difference` measures
    difference: float | None = None  # over the `scored` pairs only: both sides valid (phase) / tracking (setpoints)
    scored: int = 0
    # Pairs valid on both sides but not scored: within a gait cycle after a stall its live service
    # recorded (`excused_windows`).
    excused: int = 0
    valid_recorded: float | None = None  # share of the recorded samples that were valid / tracking
    valid_rerun: float | None = None  # the same share in the re-run
    agreement: float | None = None  # share of re-run samples whose validity / mode matches the recorded one


@dataclass
class OfflineResult:
    out_path: Path
    inputs: int
    outputs: int
    recorded_s: float
    wall_s: float
    cores: list[str]
    keys: list[KeyComparison] = field(default_factory=list)
    pilot: str = ""  # the profile the cores started with, and where it came from
    config_source: str = ""

    def to_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins({**self.__dict__, "out_path": str(self.out_path),
                                    "keys": [k.__dict__ for k in self.keys]})

    def describe(self) -> str:
        lines = [f"offline re-run of {', '.join(self.cores)}: {self.inputs} inputs, {self.recorded_s:.1f} s recorded, "
                 f"{self.outputs} outputs in {self.wall_s:.2f} s -> {self.out_path}",
                 f"pilot at start: {self.pilot}; config: {self.config_source}",
                 "valid: share of samples valid (phase) or tracking (setpoints), recorded / re-run; agree: share "
                 "of re-run samples with the recorded one's flag; difference over the samples valid on both sides, "
                 "less those excused (a gait cycle after a stall the live service recorded)",
                 f"{'key':40s} {'recorded':>8s} {'re-run':>8s} {'valid':>11s} {'agree':>6s}  difference"]
        for k in self.keys:
            excused = f", {k.excused} excused" if k.excused else ""
            diff = "" if k.difference is None else f"{k.metric} {k.difference:.4g} (n {k.scored}{excused})"
            valid = "" if k.valid_recorded is None else f"{k.valid_recorded:.2f}/{k.valid_rerun:.2f}"
            agree = "" if k.agreement is None else f"{k.agreement:.3f}"
            lines.append(f"{k.key:40s} {k.recorded:8d} {k.rerun:8d} {valid:>11s} {agree:>6s}  {diff}")
        return "\n".join(lines)


def load_inputs(paths: Iterable[str | Path]) -> tuple[list[Recorded], int, ScanResult]:
    """All recorded messages on CLOCK_MONOTONIC reception time, in time order; plus the offset."""
    out: list[Recorded] = []
    types: dict[str, type[Message] | None] = {}
    offset: int | None = None
    first = ScanResult()
    check = SeqCheck()
    for i, path in enumerate(paths):
        found = first if i == 0 else ScanResult()
        file_offset: int | None = None
        for channel, m in scan(path, found):
            if file_offset is None:
                file_offset = wall_minus_monotonic_ns(found)
                offset = file_offset if offset is None else offset
            if channel.topic not in types:
                types[channel.topic] = message_type(channel.topic)
            cls = types[channel.topic]
            msg = None
            if cls is not None:
                try:
                    msg = decode(cls, m.data)
                except PayloadError:
                    continue  # online, the services drop it as well
            if msg is not None and not check.keep(channel.topic, msg.source, msg.seq, msg.stamp_ns):
                continue  # written twice by a restarted recorder
            t = m.log_time - file_offset if file_offset is not None else (msg.stamp_ns if msg else m.log_time)
            out.append(Recorded(t, channel.topic, m.data, msg))
    out.sort(key=lambda r: r.t_ns)
    return out, offset or 0, first


def run_cores(cores: Sequence[ServiceCore], inputs: list[tuple[int, str, Message]], progress: bool = False,
              spans: dict[str, tuple[int, int, int]] | None = None,
              stalls: dict[str, list[tuple[int, int]]] | None = None):
    """Yield `(t_ns, core_name, key, msg, payload)` for every output, in time order, deterministically.
    `spans`: per core name, (when it started: it sees nothing before, its first tick, when it ended:
    nothing after); default: from the first input to the last. `stalls`: per core name, sorted
    windows (from, to) in which its live service could not run (`live_stalls`): the core neither
    ticks nor handles inputs there; what reached it meanwhile it handles at the window's end, in
    order, then ticks, as the live service did when it ran again."""
    queue: list[tuple[int, int, int, Any]] = []
    order = 0

    def push(t_ns: int, kind: int, item: Any) -> None:
        nonlocal order
        heapq.heappush(queue, (t_ns, kind, order, item))
        order += 1

    consumers: dict[str, list[ServiceCore]] = {}

    def consumers_of(key: str) -> list[ServiceCore]:
        found = consumers.get(key)
        if found is None:
            found = consumers[key] = [c for c in cores if any(matches(p, key) for p in c.inputs)]
        return found

    if not inputs:
        return
    start, end = inputs[0][0], inputs[-1][0]
    live = {c.name: (spans or {}).get(c.name, (start, start, end)) for c in cores}
    windows = {c.name: _Windows((stalls or {}).get(c.name, [])) for c in cores}
    for c in cores:
        if c.tick_hz:
            push(live[c.name][1], _TICK, (c, int(1e9 / c.tick_hz)))
    seq: collections.Counter[str] = collections.Counter()
    feed = iter(inputs)
    pending = next(feed, None)
    bar = tqdm(total=len(inputs), desc="offline", unit="msg", disable=not progress, mininterval=1.0)

    types: dict[str, type[Message] | None] = {}
    # What the router kept for a service that started later (keys.LATCHED): delivered when it starts.
    latched: dict[str, dict[str, Message]] = {c.name: {} for c in cores}
    started: set[str] = set()

    def start(core: ServiceCore, t_ns: int):
        started.add(core.name)
        for key, msg in latched[core.name].items():
            yield from emit(core, t_ns, core.handle(key, msg, t_ns))

    def emit(core: ServiceCore, t_ns: int, outputs: list[Output]):
        for key, fields in outputs:
            cls = types[key] if key in types else types.setdefault(key, message_type(key))
            if cls is None:
                raise OfflineError(f"{core.name} produced {key!r}, a key outside the contract")
            # Through the codec, as online: the output must validate like any received message.
            payload = encode(cls(stamp_ns=t_ns, source=core.name, seq=seq[key], **fields))
            msg = decode(cls, payload)
            seq[key] += 1
            yield t_ns, core.name, key, msg, payload
            push(t_ns, _INPUT, (key, msg))

    while True:
        # Recorded inputs enter the queue lazily, so outputs interleave at the right instants.
        if pending is not None and (not queue or pending[0] <= queue[0][0]):
            push(pending[0], _INPUT, (pending[1], pending[2]))
            pending = next(feed, None)
            bar.update()
        if not queue:
            break
        t_ns, kind, _order, item = heapq.heappop(queue)
        if kind == _DEFERRED:
            core, key, msg = item
            if core.name not in started:  # the live service took its latched inputs, then its queue
                yield from start(core, t_ns)
            yield from emit(core, t_ns, core.handle(key, msg, t_ns))
        elif kind == _TICK:
            core, period_ns = item
            if t_ns > min(end, live[core.name][2]):
                continue  # stop ticking after the last recorded input, or when the live service ended
            if (resume := windows[core.name].end_of(t_ns)) is not None:
                push(resume, _TICK, item)  # the live tick loop skips what it missed (no burst)
                continue
            if core.name not in started:
                yield from start(core, t_ns)
            yield from emit(core, t_ns, core.tick(t_ns))
            push(t_ns + period_ns, _TICK, item)
        else:
            key, msg = item
            for core in consumers_of(key):
                if live[core.name][0] <= t_ns <= live[core.name][2]:
                    if (resume := windows[core.name].end_of(t_ns)) is not None:
                        push(resume, _DEFERRED, (core, key, msg))
                        continue
                    if core.name not in started:
                        yield from start(core, t_ns)
                    yield from emit(core, t_ns, core.handle(key, msg, t_ns))
                elif t_ns < live[core.name][0] and key in keys.LATCHED:
                    latched[core.name][key] = msg
    bar.close()


class _Windows:
    """Sorted, merged (from, to) windows; `end_of(t)`: the end of the one strictly holding t, else None."""

    def __init__(self, windows: Iterable[tuple[int, int]]) -> None:
        merged: list[list[int]] = []
        for a, b in sorted(windows):
            if merged and a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        self.starts = [a for a, _ in merged]
        self.ends = [b for _, b in merged]

    def end_of(self, t_ns: int) -> int | None:
        i = bisect.bisect_left(self.starts, t_ns) - 1
        return self.ends[i] if i >= 0 and t_ns < self.ends[i] else None


def _circular_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(a - b) % 1.0
    return np.minimum(d, 1.0 - d)


def _nearest(t_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into sorted `t_ref` of the sample nearest to each of `t`."""
    if len(t_ref) == 1:
        return np.zeros(len(t), dtype=int)
    idx = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    left_closer = (t - t_ref[idx - 1]) < (t_ref[idx] - t)
    return idx - left_closer


def _pairs(rec: list[tuple[int, Message]], new: list[tuple[int, Message]]) -> np.ndarray:
    """For each re-run sample, the recorded one it is compared with: the one computed from the same
    input (`input_stamp_ns`, phase estimates) where there is one, else the nearest in production
    time (`stamp_ns` live, the re-run's own time offline: both the moment the core computed it)."""
    order = sorted(range(len(rec)), key=lambda i: rec[i][1].stamp_ns)
    t_rec = np.array([rec[i][1].stamp_ns for i in order], dtype=np.int64)
    match = np.array(order)[_nearest(t_rec, np.array([t for t, _ in new], dtype=np.int64))]
    by_input: dict[int, int] = {}
    for i, (_t, m) in enumerate(rec):
        stamp = getattr(m, "input_stamp_ns", None)
        if isinstance(m, GaitPhase) and stamp is not None:
            by_input.setdefault(stamp, i)
    for j, (_t, m) in enumerate(new):
        stamp = getattr(m, "input_stamp_ns", None)
        if isinstance(m, GaitPhase) and stamp in by_input:
            match[j] = by_input[stamp]
    return match


def _valid(samples: list[tuple[int, Message]], how: processes.Comparison) -> np.ndarray:
    if how.valid is None:
        return np.ones(len(samples), bool)
    name, value = how.valid
    return np.array([getattr(m, name) == value for _, m in samples])


def excused_windows(stalls: dict[str, list[tuple[int, int]]], cycle_s: float) -> dict[str, list[tuple[int, int]]]:
    """Per live service, where its outputs are not scored: from each stall it recorded to a gait cycle
    after it. Which of its inputs a stalled service handled first when it ran again (each input key
    has its own reader, the tick its own thread) is not recorded, and the re-run takes them in time
    order: a joint state that was stale live but not offline makes the live cycle restart from
    where the joint is, and the two differ until both anchor the next cycle where the joints are."""
    cycle_ns = int(cycle_s * 1e9)
    return {name: [(a, b + cycle_ns) for a, b in windows] for name, windows in stalls.items()}


def compare(recorded: dict[str, list[tuple[int, Message]]], rerun: dict[str, list[tuple[int, Message]]],
            excused: dict[str, list[tuple[int, int]]] | None = None) -> list[KeyComparison]:
    """Per output key of the re-run cores: counts, valid shares, and how far the re-run is from what
    was recorded, as its row of the process table declares (`Output.compared`), scored only where
    both sides are valid (phase) or tracking (setpoints), and not inside a window of `excused` (per
    producing service: `excused_windows`), which are counted apart."""
    out = []
    windows = {name: _Windows(w) for name, w in (excused or {}).items()}
    for key in sorted(rerun):
        rec, new = recorded.get(key, []), rerun[key]
        item = KeyComparison(key, len(rec), len(new))
        out.append(item)
        if not rec:
            continue
        output = processes.output_of(key)
        how = output.compared if output is not None else None
        if how is None:
            continue
        match = _pairs(rec, new)
        ok_rec, ok_new = _valid(rec, how), _valid(new, how)
        item.valid_recorded, item.valid_rerun = float(ok_rec.mean()), float(ok_new.mean())
        item.agreement = float(np.mean(ok_new == ok_rec[match]))
        stalled = windows.get(rec[0][1].source)
        in_window = np.array([stalled is not None and stalled.end_of(t) is not None for t, _ in new], bool)
        item.excused = int((ok_new & ok_rec[match] & in_window).sum())
        both = ok_new & ok_rec[match] & ~in_window
        item.scored = int(both.sum())
        if not both.any():
            continue
        a = np.array([getattr(m, how.field) for _, m in new])[both]
        b = np.array([getattr(rec[i][1], how.field) for i in match[both]])
        item.metric = how.label
        if how.metric == "circular_mae":
            item.difference = float(np.mean(_circular_abs_diff(a, b)))
        elif how.metric == "rms":
            item.difference = float(np.sqrt(np.mean((a - b) ** 2)))
        else:
            item.difference = float(np.mean(np.abs(a - b)))
    return out


def delivery_times(recorded: list[Recorded], names: set[str]) -> list[int]:
    """When the live services had each recorded message (module docstring): a joint sample that a
    live phase estimate names as its input, at that estimate's stamp; any other message at its own
    stamp (the sender's CLOCK_MONOTONIC), or its receive time where it has none."""
    handled: dict[tuple[str, int], int] = {}
    for r in recorded:
        m = r.msg
        if isinstance(m, GaitPhase) and m.source in names and m.input_stamp_ns is not None:
            handled.setdefault((m.leg, m.input_stamp_ns), m.stamp_ns)
    out = []
    for r in recorded:
        m = r.msg
        if m is None:
            out.append(r.t_ns)
        elif isinstance(m, JointState) and (live := handled.get((m.leg, m.stamp_ns))) is not None:
            out.append(max(m.stamp_ns, live))
        else:
            out.append(m.stamp_ns)
    return out


def live_spans(recorded: list[Recorded], names: set[str]) -> dict[str, tuple[int, int, int]]:
    """Per live service: when it started (its first recorded message, the health it publishes once
    its inputs are subscribed: it had nothing before), its
    first tick (its first output other than health: the live tick grid, which the period's 1 Hz
    output makes visible) and when it ended (its last message). A re-run core without a live
    counterpart runs from the first input to the last."""
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    first_output: dict[str, int] = {}
    for r in recorded:
        m = r.msg
        if m is None or m.source not in names:
            continue
        first[m.source] = min(first.get(m.source, m.stamp_ns), m.stamp_ns)
        last[m.source] = max(last.get(m.source, m.stamp_ns), m.stamp_ns)
        if not matches(keys.ALL_HEALTH, r.key):
            first_output[m.source] = min(first_output.get(m.source, m.stamp_ns), m.stamp_ns)
    return {name: (t, first_output.get(name, t), last[name]) for name, t in first.items()}


def live_stalls(recorded: list[Recorded], names: set[str]) -> dict[str, list[tuple[int, int]]]:
    """Per live service, the windows in which it could not run (its health messages' `stalls_ns`)."""
    out: dict[str, list[tuple[int, int]]] = collections.defaultdict(list)
    for r in recorded:
        m = r.msg
        if isinstance(m, Health) and m.source in names:
            out[m.source] += [(int(a), int(b)) for a, b in m.stalls_ns if b > a]
    return dict(out)


def recorded_config(meta: dict[str, dict[str, str]], local: Config) -> tuple[Config, str, str]:
    """The configuration the live run had (its `config` metadata over the local one, so keys added
    since keep their defaults), and no pilot state file: the services start with the recording's
    `pilot` metadata record where there is one (the state file the live services read), else the
    recorded config's pilot; the recorded profiles follow at their times.
    Returns (config, where the config came from, the starting pilot)."""
    raw = msgspec.to_builtins(local)
    source = "local (the recording has no config metadata)"
    text = meta.get("config", {}).get("json")
    if text:
        try:
            stored = msgspec.json.decode(text)
            # Keys renamed or dropped since the recording (e.g. can.udp_port) are left out, not fatal.
            merged = {**raw, **{k: ({**raw[k], **{kk: vv for kk, vv in v.items() if kk in raw[k] or k == "joints"}}
                                    if isinstance(v, dict) and isinstance(raw.get(k), dict) else v)
                                for k, v in stored.items() if k in raw}}
            cfg = msgspec.convert(merged, Config, strict=False)
            raw, source = msgspec.to_builtins(cfg), "the recording's"
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            source = f"local (the recording's config is unreadable: {exc})"
    pilot = {**raw["pilot"], "state_file": NO_PILOT_STATE}
    origin = "the config"
    stored_pilot = {k: v for k, v in meta.get("pilot", {}).items() if k != "source"}
    if stored_pilot:
        try:
            numbers = {k: float(v) if k != "sex" else v for k, v in stored_pilot.items()}
            pilot.update(validate_profile(numbers))
            origin = "the recording's pilot state"
        except (PilotStateError, ValueError) as exc:
            origin = f"the config (the recording's pilot state is invalid: {exc})"
    cfg = msgspec.convert({**raw, "pilot": pilot}, Config, strict=False)
    described = (f"{cfg.pilot.age_years:g} y, {cfg.pilot.sex}, {cfg.pilot.height_m:g} m, {cfg.pilot.mass_kg:g} kg "
                 f"({origin})")
    return cfg, source, described


def rerun(cfg: Config, files: Sequence[str | Path], model_dir: Path, out_path: Path,
          cores: Sequence[ServiceCore] | None = None, progress: bool = True, with_bridge: bool = True,
          ) -> OfflineResult:
    """Re-run `cores` (default: the three services on `model_dir`, configured as the recording was)
    on the recording `files`; and, `with_bridge` where the recording has the frames the live bridge
    received, the bridge's core on them and on the recorded setpoints (`bridge_pass`)."""
    started = time.perf_counter()
    recorded, offset, found = load_inputs(files)
    if not recorded:
        raise OfflineError(f"no readable messages in {', '.join(map(str, files))}")
    meta = metadata_dict(found)
    run_cfg, config_source, pilot = recorded_config(meta, cfg)
    cores = list(cores) if cores is not None else build_cores(run_cfg, model_dir)
    names = {c.name for c in cores}
    consumed: dict[str, bool] = {}
    for key in {r.key for r in recorded}:
        consumed[key] = any(matches(p, key) for c in cores for p in c.inputs)
    times = delivery_times(recorded, names)
    spans = live_spans(recorded, names | {OfflineBridge.name})
    stalls = live_stalls(recorded, names)
    inputs = sorted(((t, r.key, r.msg) for t, r in zip(times, recorded, strict=True)
                     if r.msg is not None and r.msg.source not in names and consumed[r.key]),
                    key=lambda item: item[0])  # stable: equal times keep the recorded order
    recorded_outputs: dict[str, list[tuple[int, Message]]] = collections.defaultdict(list)
    for r in recorded:
        if r.msg is not None and r.msg.source in names:
            recorded_outputs[r.key].append((r.t_ns, r.msg))

    first_t = min(recorded[0].t_ns, inputs[0][0]) if inputs else recorded[0].t_ns
    meta_out = {
        "software": meta.get("software", {}),
        "config": meta.get("config", {}),
        "offline": {"source": ", ".join(map(str, files)), "models_dir": str(model_dir),
                    "cores": ", ".join(c.name for c in cores), "pilot": pilot, "config": config_source},
        "models": model_versions_in(run_cfg, model_dir),
    }
    one_file = msgspec.structs.replace(cfg.record, rotate_size_mb=math.inf, rotate_minutes=math.inf)
    writer = RecordingWriter(out_path, one_file, meta_out, [], clock=lambda: (first_t + offset, first_t))
    writer.open_next()
    new_outputs: dict[str, list[tuple[int, Message]]] = collections.defaultdict(list)
    bridge_outputs: dict[str, list[tuple[int, Message]]] = collections.defaultdict(list)
    passes = [run_cores(cores, inputs, progress=progress, spans=spans, stalls=stalls)]
    bridge = bridge_pass(run_cfg, recorded, meta, spans) if with_bridge else None
    if bridge is not None:
        bridge_core, bridge_inputs = bridge
        passes.append(run_cores([bridge_core], bridge_inputs, spans=spans))
        inputs += bridge_inputs
    n_out = 0
    for t_ns, core, key, msg, payload in heapq.merge(*passes, key=lambda output: output[0]):
        writer.write(t_ns + offset, key, payload)
        (bridge_outputs if core == OfflineBridge.name else new_outputs)[key].append((t_ns, msg))
        n_out += 1
    writer.close()
    periods = [r.msg.period_s for r in recorded if isinstance(r.msg, GaitPeriod) and r.msg.source in names]
    cycle_s = max(periods, default=run_cfg.phase.default_period_s)
    comparisons = compare(recorded_outputs, new_outputs, excused_windows(stalls, cycle_s))
    if bridge is not None:
        comparisons += compare_bridge(recorded, bridge_outputs)
    return OfflineResult(
        out_path=out_path, inputs=len(inputs), outputs=n_out,
        recorded_s=(recorded[-1].t_ns - recorded[0].t_ns) / 1e9, wall_s=time.perf_counter() - started,
        cores=[c.name for c in cores] + ([OfflineBridge.name] if bridge is not None else []), keys=comparisons,
        pilot=pilot, config_source=config_source,
    )


def bridge_pass(cfg: Config, recorded: list[Recorded], meta: dict[str, dict[str, str]],
                spans: dict[str, tuple[int, int, int]]) -> tuple[OfflineBridge, list[tuple[int, str, Message]]] | None:
    """The bridge core and its inputs, where the recording has the live bridge's received frames:
    each frame at the time the bridge saw it; setpoints and commands at their `stamp_ns`."""
    if OfflineBridge.name not in spans:
        return None
    inputs: list[tuple[int, str, Message]] = []
    for r in recorded:
        m = r.msg
        if m is None:
            continue
        if r.key == keys.CAN_RX and m.source == OfflineBridge.name:
            inputs += one_per_frame(r.key, m)  # type: ignore[arg-type]
        elif matches(keys.ALL_JOINT_SETPOINTS, r.key) or r.key == keys.PILOT_COMMAND:
            inputs.append((m.stamp_ns, r.key, m))
    if not any(k == keys.CAN_RX for _t, k, _m in inputs):
        return None
    inputs.sort(key=lambda item: item[0])
    offsets = calibration_offsets({"zero_offset_deg": meta.get("calibration", {})})  # the recorder's record
    return OfflineBridge(cfg, spans[OfflineBridge.name][0], offsets), inputs


def _setpoint_frames(batches: list[tuple[int, Message]]) -> dict[int, list[tuple[int, float, str]]]:
    """Per node, (t_ns, position, mode) of every setpoint frame in `exo/can/tx` batches."""
    out: dict[int, list[tuple[int, float, str]]] = collections.defaultdict(list)
    for _t, batch in batches:
        for f in batch.frames:  # type: ignore[attr-defined]
            found = protocol.classify(f.arbitration_id)
            if found is None or found[0] is not protocol.FrameKind.SETPOINT:
                continue
            frame = protocol.decode(protocol.from_raw(f))
            out[frame.node].append((f.t_ns, frame.signals["position"], protocol.MODE_NAMES[int(frame.signals["mode"])]))
    return out


def compare_bridge(recorded: list[Recorded], new: dict[str, list[tuple[int, Message]]]) -> list[KeyComparison]:
    """The re-run bridge against the live one: setpoint frames (count), and for each tracking frame
    the first recorded frame of its node sent at or after it: the share equal in mode and within the
    encoding's resolution in position, and the RMS position difference; faults raised (count)."""
    live_tx = [(r.t_ns, r.msg) for r in recorded if r.key == keys.CAN_TX and r.msg is not None]
    live_faults = [r for r in recorded if r.key == keys.FAULT and r.msg is not None
                   and r.msg.source == OfflineBridge.name and getattr(r.msg, "active", False)]
    ours, theirs = _setpoint_frames(new.get(keys.CAN_TX, [])), _setpoint_frames(live_tx)
    item = KeyComparison(f"{keys.CAN_TX} setpoint frames", sum(map(len, theirs.values())), sum(map(len, ours.values())))
    diffs, same_mode = [], []
    for node, frames in ours.items():
        live = theirs.get(node)
        if not live:
            continue
        # The live frame of the same setpoint is the first one sent at or after its stamp (the time
        # the re-run sent it): the live bridge sent it on arrival.
        t_live = np.array([t for t, _p, _m in live], dtype=np.int64)
        t_ours = np.array([t for t, _p, _m in frames], dtype=np.int64)
        idx = np.minimum(np.searchsorted(t_live, t_ours, side="left"), len(live) - 1)
        # Scored: the frames of setpoints (the inputs are the same). A watchdog's hold repeats the
        # position latched when the hold began, from whichever state frame the live bridge had read.
        tracked = [k for k, f in enumerate(frames) if f[2] == "track"]
        diffs += [frames[k][1] - live[idx[k]][1] for k in tracked]
        same_mode += [live[idx[k]][2] == "track" for k in tracked]
    if diffs:
        d = np.abs(np.array(diffs))
        item.metric, item.scored = "RMS position of tracking frames (rad)", len(d)
        item.difference = float(np.sqrt(np.mean(d**2)))
        item.agreement = float(np.mean((d <= protocol.POSITION_RESOLUTION_RAD + 1e-12) & np.array(same_mode)))
    new_faults = [m for _t, m in new.get(keys.FAULT, []) if getattr(m, "active", False)]
    return [item, KeyComparison(f"{keys.FAULT} (bridge, raised)", len(live_faults), len(new_faults))]


def model_versions_in(cfg: Config, model_dir: Path) -> dict[str, str]:
    return model_versions(msgspec.structs.replace(cfg, models=msgspec.structs.replace(cfg.models,
                                                                                     dir=str(model_dir))))
