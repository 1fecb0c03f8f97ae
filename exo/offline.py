"""`exo replay FILE.mcap --offline --models DIR --out NEW.mcap`: re-run phase, period and trajectory on
a recording's inputs, with other models, deterministically and as fast as the CPU allows.

The three cores run in ONE event loop ordered by time (a priority queue): recorded inputs, each
core's ticks at its `tick_hz`, and every core's outputs, which are fed back at once to every core
that consumes them (phase → period and trajectory, period → trajectory), as Zenoh does online.
Recorded messages that the re-run services themselves published are left out: the re-run replaces
them. Times are CLOCK_MONOTONIC like the messages' `stamp_ns`: a recorded message arrives at its
receive time (log time minus the wall-minus-monotonic offset stored in the file), so the cores'
freshness checks see the same ages as online. With one core, the loop does exactly what
`shared.service.drive_offline` does (ticks at a time come before a message at that time).

The new file holds the re-run outputs (headers: source = core name, seq per key, stamp_ns = the
time the core produced it; log time = that time on the recording's wall clock, so it lines up with
the original file in Foxglove).
"""

from __future__ import annotations

import collections
import heapq
import importlib
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from tqdm import tqdm

from recorder.reader import ScanResult, metadata_dict, scan, wall_minus_monotonic_ns
from recorder.recorder import model_versions
from recorder.writer import RecordingWriter
from shared import keys
from shared.config import Config
from shared.messages import Message, PayloadError, decode, encode, matches, message_type
from shared.service import Output, ServiceCore

CORES = (  # (module, class); the order only breaks ties between events at the same instant
    ("services.phase.core", "PhaseCore"),
    ("services.period.core", "PeriodCore"),
    ("services.trajectory.core", "TrajectoryCore"),
)

# Event kinds, in the order they run when they fall on the same nanosecond.
_TICK, _INPUT = 0, 1


class OfflineError(RuntimeError):
    pass


def build_cores(cfg: Config, model_dir: Path) -> list[ServiceCore]:
    """The three service cores on the models of `model_dir` (a clear error if one cannot load)."""
    cores = []
    for module_name, class_name in CORES:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise OfflineError(f"{module_name} is not available: {exc}") from exc
        try:
            cores.append(getattr(module, class_name)(cfg, model_dir))
        except RuntimeError as exc:  # ModelLoadError and friends
            raise OfflineError(f"cannot load {class_name} from {model_dir}: {exc}") from exc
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
    difference: float | None = None


@dataclass
class OfflineResult:
    out_path: Path
    inputs: int
    outputs: int
    recorded_s: float
    wall_s: float
    cores: list[str]
    keys: list[KeyComparison] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins({**self.__dict__, "out_path": str(self.out_path),
                                    "keys": [k.__dict__ for k in self.keys]})

    def describe(self) -> str:
        lines = [f"offline re-run of {', '.join(self.cores)}: {self.inputs} inputs, {self.recorded_s:.1f} s recorded, "
                 f"{self.outputs} outputs in {self.wall_s:.2f} s -> {self.out_path}",
                 f"{'key':44s} {'recorded':>9s} {'re-run':>9s}  difference"]
        for k in self.keys:
            diff = "" if k.difference is None else f"{k.metric} {k.difference:.4g}"
            lines.append(f"{k.key:44s} {k.recorded:9d} {k.rerun:9d}  {diff}")
        return "\n".join(lines)


def load_inputs(paths: Iterable[str | Path]) -> tuple[list[Recorded], int, ScanResult]:
    """All recorded messages on CLOCK_MONOTONIC reception time, in time order; plus the offset."""
    out: list[Recorded] = []
    types: dict[str, type[Message] | None] = {}
    offset: int | None = None
    first = ScanResult()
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
            t = m.log_time - file_offset if file_offset is not None else (msg.stamp_ns if msg else m.log_time)
            out.append(Recorded(t, channel.topic, m.data, msg))
    out.sort(key=lambda r: r.t_ns)
    return out, offset or 0, first


def run_cores(cores: Sequence[ServiceCore], inputs: list[tuple[int, str, Message]], progress: bool = False):
    """Yield `(t_ns, core_name, key, msg, payload)` for every output, in time order, deterministically."""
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
    start = inputs[0][0]
    for c in cores:
        if c.tick_hz:
            push(start, _TICK, (c, int(1e9 / c.tick_hz)))
    end = inputs[-1][0]
    seq: collections.Counter[str] = collections.Counter()
    feed = iter(inputs)
    pending = next(feed, None)
    bar = tqdm(total=len(inputs), desc="offline", unit="msg", disable=not progress, mininterval=1.0)

    types: dict[str, type[Message] | None] = {}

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
        if kind == _TICK:
            core, period_ns = item
            if t_ns > end:
                continue  # stop ticking after the last recorded input
            yield from emit(core, t_ns, core.tick(t_ns))
            push(t_ns + period_ns, _TICK, item)
        else:
            key, msg = item
            for core in consumers_of(key):
                yield from emit(core, t_ns, core.handle(key, msg, t_ns))
    bar.close()


def _circular_abs_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(a - b) % 1.0
    return np.minimum(d, 1.0 - d)


def _nearest(t_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index into sorted `t_ref` of the sample nearest to each of `t`."""
    idx = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    left_closer = (t - t_ref[idx - 1]) < (t_ref[idx] - t)
    return idx - left_closer


def compare(recorded: dict[str, list[tuple[int, Message]]], rerun: dict[str, list[tuple[int, Message]]],
            ) -> list[KeyComparison]:
    """Per output key: counts, and how far the re-run is from what was recorded at the same instants."""
    out = []
    for key in sorted(set(recorded) | set(rerun)):
        rec, new = recorded.get(key, []), rerun.get(key, [])
        item = KeyComparison(key, len(rec), len(new))
        if rec and new:
            t_rec = np.array([t for t, _ in rec], dtype=np.int64)
            t_new = np.array([t for t, _ in new], dtype=np.int64)
            match = _nearest(t_rec, t_new) if len(t_rec) > 1 else np.zeros(len(t_new), dtype=int)
            if matches(keys.ALL_GAIT_PHASES, key):
                a = np.array([m.phase for _, m in new])
                b = np.array([rec[i][1].phase for i in match])
                item.metric, item.difference = "circular MAE (cycles)", float(np.mean(_circular_abs_diff(a, b)))
            elif matches(keys.ALL_JOINT_SETPOINTS, key):
                a = np.array([m.position_rad for _, m in new])
                b = np.array([rec[i][1].position_rad for i in match])
                item.metric, item.difference = "RMS position (rad)", float(np.sqrt(np.mean((a - b) ** 2)))
            elif key == keys.GAIT_PERIOD:
                a = np.array([m.period_s for _, m in new])
                b = np.array([rec[i][1].period_s for i in match])
                item.metric, item.difference = "MAE period (s)", float(np.mean(np.abs(a - b)))
        out.append(item)
    return out


def rerun(cfg: Config, files: Sequence[str | Path], model_dir: Path, out_path: Path,
          cores: Sequence[ServiceCore] | None = None, progress: bool = True) -> OfflineResult:
    """Re-run `cores` (default: the three services on `model_dir`) on the recording `files`."""
    cores = list(cores) if cores is not None else build_cores(cfg, model_dir)
    names = {c.name for c in cores}
    started = time.perf_counter()
    recorded, offset, found = load_inputs(files)
    if not recorded:
        raise OfflineError(f"no readable messages in {', '.join(map(str, files))}")
    consumed: dict[str, bool] = {}
    for key in {r.key for r in recorded}:
        consumed[key] = any(matches(p, key) for c in cores for p in c.inputs)
    inputs = [(r.t_ns, r.key, r.msg) for r in recorded
              if r.msg is not None and r.msg.source not in names and consumed[r.key]]
    recorded_outputs: dict[str, list[tuple[int, Message]]] = collections.defaultdict(list)
    for r in recorded:
        if r.msg is not None and r.msg.source in names:
            recorded_outputs[r.key].append((r.t_ns, r.msg))

    first_t = recorded[0].t_ns
    meta = metadata_dict(found)
    meta_out = {
        "software": meta.get("software", {}),
        "config": meta.get("config", {}),
        "offline": {"source": ", ".join(map(str, files)), "models_dir": str(model_dir),
                    "cores": ", ".join(c.name for c in cores)},
        "models": model_versions_in(cfg, model_dir),
    }
    one_file = msgspec.structs.replace(cfg.record, rotate_size_mb=math.inf, rotate_minutes=math.inf)
    writer = RecordingWriter(out_path, one_file, meta_out, [], clock=lambda: (first_t + offset, first_t))
    writer.open_next()
    new_outputs: dict[str, list[tuple[int, Message]]] = collections.defaultdict(list)
    n_out = 0
    for t_ns, _core, key, msg, payload in run_cores(cores, inputs, progress=progress):
        writer.write(t_ns + offset, key, payload)
        new_outputs[key].append((t_ns, msg))
        n_out += 1
    writer.close()
    return OfflineResult(
        out_path=out_path, inputs=len(inputs), outputs=n_out,
        recorded_s=(recorded[-1].t_ns - first_t) / 1e9, wall_s=time.perf_counter() - started,
        cores=[c.name for c in cores], keys=compare(recorded_outputs, new_outputs),
    )


def model_versions_in(cfg: Config, model_dir: Path) -> dict[str, str]:
    return model_versions(msgspec.structs.replace(cfg, models=msgspec.structs.replace(cfg.models,
                                                                                     dir=str(model_dir))))
