"""The recorder process (`exo record`, started by `exo up`): every message on `exo/**` to MCAP.

Zenoh's callback thread copies the key and the payload bytes out of the sample, stamps them with
the wall clock and offers them to a `RecordQueue` (bounded in messages and bytes; when the writer
falls behind, raw CAN frames and health are thinned first and the keys that record what was
commanded are kept: recorder/queue.py). A writer thread does the rest, in batches. So the recorder
never slows the control path, and owns every byte it writes: what is refused is counted per key
(`drops`, `drops:<key>`) and reported (log warning + `exo/fault`).

Nothing lost (docs/recording.md): the publishers of `keys.RECOVERED` are Zenoh advanced publishers
with a bounded cache; the recorder starts by querying every cache, so a recorder that restarts (or
starts late) first writes what it missed (readers count a message written twice once). I/O errors
(disk full, unwritable directory) raise a fault; the queue is then the buffer: the writer stops
taking from it, keeps the messages of the chunk that failed, tries a new file every `RETRY_S` and
writes them all there, in receive order. Only what the queue refuses meanwhile is lost; every file
after such a loss holds a `record_lost` metadata record with the counts per key.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import queue as queue_mod
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

import shared
from recorder.queue import RecordQueue
from recorder.writer import RecordingWriter
from shared import keys
from shared.artifact import ModelLoadError, read_header
from shared.config import PROJECT_ROOT, Config, default_config_text
from shared.node import Node, cache_samples

FLUSH_S = 1.0  # longest time a message waits in an open chunk (bounds what a SIGKILL loses)
RETRY_S = 1.0  # after an I/O error, try a new file this often (the queue buffers meanwhile)
REPORT_S = 1.0  # at most one drop/loss fault per this interval
IDLE_SLEEP_S = 0.005
GIL_SWITCH_S = 0.0005  # default 5 ms: long enough for Zenoh's buffers to overflow at 20 kmsg/s
BATCH = 512  # messages the writer takes from the queue at once
HISTORY_TIMEOUT_S = 2.0  # per key, for the publishers' caches to answer
HISTORY_PAGE = 500  # samples per query to one cache (fits Zenoh's queue: docs/recording.md)
MAX_RECOVERIES = 1000  # gaps waiting to be fetched again; more are left as gaps (reported)
# Once told to stop, the longest the recorder waits for the last words still in transit: well inside
# the supervisor's STOP_TIMEOUT_S (5 s), which also covers finishing the file.
DRAIN_MAX_S = 2.0
DRAIN_POLL_S = 0.05
HEALTH_PREFIX = keys.health("")
STOPPING = b'"state":"stopping"'  # a Node's final health (shared/node.py: close)
TRIM_BACKLOG_BYTES = 4 * 1024 * 1024  # a drained backlog above this hands its freed memory back (see _run)


def _release_free_memory() -> None:
    """glibc keeps the heap a drained backlog grew to (fragmented by the bytes still alive in it);
    malloc_trim returns its free pages to the OS, so the RSS falls back after a burst."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).malloc_trim(0)


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(PROJECT_ROOT), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=2)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def model_versions(cfg: Config) -> dict[str, str]:
    """Kind, format version, creation date and checksum of each model file present."""
    out: dict[str, str] = {}
    for name in (f for f in cfg.models.__struct_fields__ if f != "dir"):  # one file per model service
        path = cfg.model_path(name)  # type: ignore[arg-type]
        try:
            header = read_header(path)
        except ModelLoadError as exc:
            out[name] = f"unavailable: {exc}"
            continue
        out[name] = msgspec.json.encode(
            {k: header.get(k) for k in ("kind", "version", "created", "sha256")} | {"file": str(path)}
        ).decode()
    return out


def pilot_metadata(cfg: Config) -> dict[str, str]:
    """The profile the services start from (saved state file, else config): `exo replay --offline`
    starts its cores from it, as the live ones did. Empty when the state file is unusable."""
    from shared.pilot_state import PilotStateError, read_profile

    try:
        profile, source = read_profile(cfg)
    except PilotStateError:
        return {}
    return {k: str(v) for k, v in profile.items()} | {"source": source}


def calibration_metadata(cfg: Config) -> dict[str, str]:
    """The encoders' zero offsets (deg, `leg_joint`) the bridge applies, as the state file held them when
    recording began (the bridge reads them at its start); empty without a usable calibration."""
    from shared.pilot_state import PilotStateError, read_calibration

    try:
        calibration = read_calibration(cfg)
    except PilotStateError:
        return {}
    if calibration is None:
        return {}
    return {k: str(v) for k, v in calibration["zero_offset_deg"].items()} | {
        "source": str(calibration["source"]), "calibrated_at": str(calibration["calibrated_at"])}


def recording_metadata(cfg: Config) -> dict[str, dict[str, str]]:
    return {
        "software": {"name": "exo-hlc", "version": shared.__version__, "git_commit": git_commit()},
        "config": {"json": msgspec.json.encode(msgspec.to_builtins(cfg)).decode(),
                   "sources": ", ".join(cfg.source_files)},
        "models": model_versions(cfg),
        "pilot": pilot_metadata(cfg),
        "calibration": calibration_metadata(cfg),
    }


def config_attachments(cfg: Config) -> list[tuple[str, str, bytes]]:
    out = []
    for source in cfg.source_files:
        if source == "<embedded defaults>":
            out.append(("default_config.toml", "application/toml", default_config_text().encode()))
            continue
        with contextlib.suppress(OSError):
            out.append((Path(source).name, "application/toml", Path(source).read_bytes()))
    return out


class Recorder:
    """Subscribes to everything and writes it through a `RecordingWriter` on its own thread."""

    def __init__(self, node: Node, cfg: Config, out_path: Path) -> None:
        self.node, self.cfg = node, cfg
        self.writer = RecordingWriter(Path(out_path), cfg.record, recording_metadata(cfg), config_attachments(cfg),
                                      keep_existing=True)
        self._queue = RecordQueue(cfg.record.queue_size, int(cfg.record.queue_mb * 1024 * 1024))
        self._accepting = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.written = 0
        self.lost = 0  # accepted but not written: still buffered when the recorder stopped on a failed disk
        self.lost_by_key: collections.Counter[str] = collections.Counter()
        self.failing = False
        self._retry: list[tuple[int, str, bytes]] = []  # the failed chunk's messages, then the rest of a batch
        self.history = 0  # messages fetched from the publishers' caches at start
        self._holding: set[str] = set()  # keys whose live messages wait for their history
        self._held: collections.defaultdict[str, list[tuple[int, str, bytes]]] = collections.defaultdict(list)
        self._hold_lock = threading.Lock()
        self.recovered = 0  # messages fetched again after a gap in transport
        self._gaps: queue_mod.Queue[tuple[str, str, int, int]] = queue_mod.Queue(maxsize=MAX_RECOVERIES)
        self._noted: dict[str, int] = {}  # losses per key already in a `record_lost` metadata record
        self._noted_since_ns = time.time_ns()
        self._reported = {"drops": 0, "lost": 0, "gaps": 0}
        self._next_report = 0.0
        self._next_retry = 0.0
        self._last_flush = time.monotonic()
        self._heard: set[str] = set()  # processes whose health reached the recorder
        self._finished: set[str] = set()  # those whose final health (state "stopping") did
        self.unheard_last_words: list[str] = []

    # -- Zenoh thread: keep it tiny ------------------------------------------------------------
    def on_sample(self, sample: Any) -> None:
        if not self._accepting:
            return
        # Copied here, before the callback returns: the recorder owns what it writes, and holds
        # none of Zenoh's receive buffers while the writer is behind.
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if key.startswith(HEALTH_PREFIX):
            name = key[len(HEALTH_PREFIX):]
            self._heard.add(name)
            if STOPPING in payload:
                self._finished.add(name)
        with self._hold_lock:  # also taken by the threads that fetch from the caches
            if key in self._holding:  # start-up: this key's history is still being fetched
                self._held[key].append((time.time_ns(), key, payload))
            else:
                self._offer(time.time_ns(), key, payload)

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._open_first()
        self._accepting = True
        self._holding = set(keys.RECOVERED)
        self.node.subscribe_raw(keys.EVERYTHING, self.on_sample)
        self._thread.start()  # the writer drains the queue meanwhile
        self._fetch_history()
        threading.Thread(target=self._recover, name="recorder-recover", daemon=True).start()

    def _fetch_history(self) -> None:
        """What each publisher of `keys.RECOVERED` still caches (`record.cache_s`), ahead of the live
        messages of its key, which wait meanwhile: a recorder that restarts or starts late begins
        with what it missed. One key after the other, in pages (`_page`)."""
        t0 = time.monotonic()
        for key in sorted(keys.RECOVERED):
            cached = self._cached_of(key)
            with self._hold_lock:
                held = self._held.pop(key, [])
                live = {_identity(p) for _t, _k, p in held}
                for entry in [*(e for e in cached if _identity(e[2]) not in live), *held]:
                    self._offer(*entry)
                self.history += len(cached)
                self._holding.discard(key)
        self.node.log.info("history fetched", messages=self.history, seconds=round(time.monotonic() - t0, 2))

    def _cached_of(self, key: str) -> list[tuple[int, str, bytes]]:
        """Everything the caches of `key` hold, oldest first: the newest sample of each, then pages of
        HISTORY_PAGE by number. The caches reply with DROP (never blocking their publisher): one
        reply of a whole cache overflowed Zenoh's transmission queue on a loaded machine and lost
        most of it; a page fits."""
        newest = self._page(key, "_max=1")
        if not newest:
            return []
        numbers = [i[1] for i in (_identity(p) for _t, _k, p in newest) if isinstance(i, tuple)]
        if not numbers:
            return newest
        top = max(numbers)
        first = max(0, top + 1 - max(cache_samples(key, self.cfg), 1))
        out: list[tuple[int, str, bytes]] = []
        for start in range(first, top + 1, HISTORY_PAGE):
            out += self._page(key, f"_sn={start}..{min(top, start + HISTORY_PAGE - 1)}")
        # Publishers that restarted recently number from 0 again: their newest may be past `top`.
        seen = {_identity(e[2]) for e in out}
        return out + [e for e in newest if _identity(e[2]) not in seen]

    def _page(self, key: str, parameters: str) -> list[tuple[int, str, bytes]]:
        replies = self.node.session.get(f"{key}/@adv/**?{parameters}", consolidation=zenoh.ConsolidationMode.NONE,
                                        accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=HISTORY_TIMEOUT_S)
        return _cached(replies)

    def _recover(self) -> None:
        """Thread: a gap in a cached key's seq (a sample shed in transport, DROP) is fetched again
        from its publisher's cache (the cache numbers samples like `seq`: one put per message)."""
        while True:
            key, source, first, last = self._gaps.get()
            wanted = {(source, s) for s in range(first, last + 1)}
            try:
                found = [e for start in range(first, last + 1, HISTORY_PAGE)
                         for e in self._page(key, f"_sn={start}..{min(last, start + HISTORY_PAGE - 1)}")
                         if _identity(e[2]) in wanted]
            except zenoh.ZError:
                return  # the session is closing
            with self._hold_lock:
                for entry in found:
                    self._offer(*entry)
            self.recovered += len(found)

    def _offer(self, log_time_ns: int, key: str, payload: bytes) -> None:
        if not self._queue.offer(log_time_ns, key, payload):
            self.node.count("drops")

    def drain(self) -> None:
        """Before the file is finished: what the processes that stopped before the recorder said last
        (their final health, each Node's last words) may still be in transit on a loaded machine. A
        recorder 1.3 s behind lost the last second of a loop that way: the trajectory's holds and every
        final counter (issue 38). Wait, at most DRAIN_MAX_S, until every process heard from that has
        left the bus (liveliness) has said them; the processes still running (the router, the
        supervisor) are not waited for. Those never heard are named in the recording."""
        deadline = time.monotonic() + DRAIN_MAX_S
        pending: set[str] = set()
        while time.monotonic() < deadline:
            try:
                alive = self.node.alive(timeout_s=DRAIN_POLL_S * 10)
            except zenoh.ZError:
                break  # the router is gone: nothing more will arrive
            pending = self._heard - self._finished - alive - {self.node.name}
            if not pending:
                return
            time.sleep(DRAIN_POLL_S)
        self.unheard_last_words = sorted(pending)
        if pending:
            self.node.log.warning("stopped without the last words of", processes=",".join(sorted(pending)),
                                  waited_s=DRAIN_MAX_S)

    def stop(self) -> None:
        """Stop accepting, write what is queued, finish the file (summary + footer)."""
        self._accepting = False
        self._done.set()
        self._thread.join()
        try:
            self._note_losses()
            if self.unheard_last_words and self.writer.is_open:
                self.writer.add_metadata("record_unheard", {"processes": ",".join(self.unheard_last_words),
                                                            "waited_s": str(DRAIN_MAX_S)})
            self.writer.flush()
            self.writer.close()
        except OSError as exc:
            self._io_failed("finish", exc)  # the chunk that failed is in _retry now
        self._count_lost(self._retry)
        self._retry = []
        self._report()
        self.node.log.info("recording finished", files=len(self.writer.paths), written=self.written,
                           drops=self.node.counters["drops"], lost=self.lost, bytes=self.writer.bytes_written)

    def health(self) -> dict[str, Any]:
        queue = self._queue
        counters = {"written": self.written, "lost": self.lost, "history": self.history,
                    "recovered": self.recovered,
                    "bytes": self.writer.bytes_written,
                    "files": len(self.writer.paths), "queued": len(queue), "queued_bytes": queue.bytes,
                    "queue_high_water": queue.high_water_messages,
                    "queue_high_water_bytes": queue.high_water_bytes,
                    "drops": self.node.counters["drops"], **self.writer.counts,
                    **{f"drops:{k}": n for k, n in queue.refused_by_key().items()}}
        if self._done.is_set():
            state = "stopping"
        else:
            state = "degraded" if self.failing or self.node.counters["drops"] else "ok"
        return {"counters": counters, "state": state}

    # -- writer thread -------------------------------------------------------------------------
    def _open_first(self) -> None:
        try:
            path = self.writer.open_next()
            self.node.log.info("recording", path=str(path))
        except OSError as exc:
            self._io_failed("open", exc)

    def _run(self) -> None:
        queue, next_check, backlog = self._queue, 0.0, 0
        while True:
            backlog = max(backlog, queue.bytes)
            if not self.writer.is_open:
                # Failing: everything waits in the queue (the buffer) until a file opens again.
                if self._done.is_set():
                    self._last_try()
                    return
                self._housekeeping(time.monotonic())
                time.sleep(IDLE_SLEEP_S)
                continue
            batch, self._retry = (self._retry or queue.take(BATCH)), []
            if not batch:
                if self._done.is_set():
                    return
                if backlog > TRIM_BACKLOG_BYTES:
                    _release_free_memory()
                    self.node.count("memory_trims")
                    backlog = 0
                self._housekeeping(time.monotonic())
                time.sleep(IDLE_SLEEP_S)
                continue
            for i, (log_time_ns, key, payload) in enumerate(batch):
                if not self._write(log_time_ns, key, payload):
                    # The failed chunk's messages (this one included), then the rest, go to the next file.
                    self._retry = self.writer.take_unpersisted() + batch[i + 1:]
                    self.writer.abandon()
                    break
                if not self.writer.is_open:  # the rotation after it failed: the rest waits for a new file
                    self._retry = self._retry + batch[i + 1:]
                    break
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 0.1
                self._housekeeping(now)

    def _last_try(self) -> None:
        """Stopping while the disk fails: new files as long as each takes some of what is buffered;
        what still cannot be written is lost."""
        pending, self._retry = self._retry + self._queue.take(self._queue.max_messages), []
        while pending:
            self._next_retry = 0.0
            self._reopen(time.monotonic())
            if not self.writer.is_open:
                break
            left: list[tuple[int, str, bytes]] = []
            for i, entry in enumerate(pending):
                if not self._write(*entry):
                    left = self.writer.take_unpersisted() + pending[i + 1:]
                    self.writer.abandon()
                    break
                if not self.writer.is_open:  # the rotation after it failed
                    left, self._retry = self._retry + pending[i + 1:], []
                    break
            if len(left) >= len(pending):
                break  # no chunk reached the disk: give up
            pending = left
        self._count_lost(pending + self._retry)
        self._retry = []

    def _count_lost(self, entries: list[tuple[int, str, bytes]]) -> None:
        for _t, key, _p in entries:
            self.lost_by_key[key] += 1
        self.lost += len(entries)

    def _write(self, log_time_ns: int, key: str, payload: bytes) -> bool:
        """Write one message; False after an I/O error (the writer keeps its unpersisted messages)."""
        try:
            self.writer.write(log_time_ns, key, payload)
        except OSError as exc:
            self._io_failed("write", exc)
            return False
        self.written += 1
        if self.writer.rotate_due():
            try:
                self._note_losses()
                self.writer.flush()
                self.node.log.info("rotated", path=str(self.writer.rotate()))
            except OSError as exc:
                self._io_failed("rotate", exc)
        return True

    def _housekeeping(self, now: float) -> None:
        if self.writer.is_open and now - self._last_flush >= FLUSH_S:
            self._last_flush = now
            try:
                self.writer.flush()
            except OSError as exc:
                self._io_failed("flush", exc)
        self._reopen(now)
        while self.writer.missing:
            gap = self.writer.missing.pop(0)
            if gap[0] in keys.RECOVERED:
                with contextlib.suppress(queue_mod.Full):
                    self._gaps.put_nowait(gap)
        if now >= self._next_report:
            self._report()

    def _reopen(self, now: float) -> None:
        if self.writer.is_open or now < self._next_retry:
            return
        self._next_retry = now + RETRY_S
        try:
            path = self.writer.open_next()
            self._note_losses()
        except OSError as exc:
            self._io_failed("open", exc)
            return
        self.failing = False
        self.node.fault("record_write_failed", f"recording again to {path} ({len(self._queue)} buffered messages"
                        " first)", severity="warning", active=False)

    def _note_losses(self) -> None:
        """A `record_lost` metadata record in the open file with the messages per key lost since the
        last one (refused by the full queue, or left unwritten by a failed disk), if any."""
        lost = collections.Counter(self._queue.refused_by_key()) + self.lost_by_key
        new = {k: n - self._noted.get(k, 0) for k, n in lost.items() if n > self._noted.get(k, 0)}
        if not new or not self.writer.is_open:
            return
        now_ns = time.time_ns()
        self.writer.add_metadata("record_lost", {k: str(n) for k, n in sorted(new.items())}
                                 | {"@since_wall_ns": str(self._noted_since_ns), "@until_wall_ns": str(now_ns)})
        self._noted, self._noted_since_ns = dict(lost), now_ns

    def _io_failed(self, action: str, exc: OSError) -> None:
        path = self.writer.current_path or (self.writer.paths[-1] if self.writer.paths else self.writer.first_path)
        if action != "write":  # after a failed write the caller first takes the unpersisted messages
            self._retry = self.writer.take_unpersisted() + self._retry
            self.writer.abandon()
        self.failing = True
        self._next_retry = time.monotonic() + RETRY_S
        self.node.count("io_errors")
        self.node.fault(
            "record_write_failed",
            f"cannot {action} {path}: {exc.strerror or exc}; buffering in memory (record.queue_size / queue_mb),"
            f" a new file every {RETRY_S:.0f} s",
            severity="warning",
        )

    def _thinned_summary(self) -> str:
        by_key = sorted(self._queue.refused_by_key().items(), key=lambda kv: -kv[1])
        return ", ".join(f"{k} {n}" for k, n in by_key[:4]) + (", ..." if len(by_key) > 4 else "")

    def _report(self) -> None:
        """New drops and losses, loudly, at most once per REPORT_S."""
        self._next_report = time.monotonic() + REPORT_S
        with contextlib.suppress(OSError):  # a failing disk is handled by the next write
            self._note_losses()
        for what, total, why in (("drops", self.node.counters["drops"], "queue full: " + self._thinned_summary()),
                                 ("lost", self.lost, "disk failing until the recorder stopped")):
            new = total - self._reported[what]
            if new > 0:
                self._reported[what] = total
                self.node.fault(f"record_{what}", f"{new} messages not recorded ({why}), {total} in total",
                                severity="warning")
        gaps = self.writer.counts["gaps"]
        if gaps > self._reported["gaps"]:
            # Lost before reaching the recorder (publishers shed load with DROP): log, not a fault.
            self.node.log.warning("sequence gaps: messages lost upstream", new=gaps - self._reported["gaps"],
                                  total=gaps)
            self._reported["gaps"] = gaps


class _Identity(msgspec.Struct):
    source: str = ""
    seq: int = -1
    stamp_ns: int = 1 << 62  # none: "now" in the min() above


_identity_decoder = msgspec.json.Decoder(_Identity)


def _identity(payload: bytes) -> tuple[str, int] | bytes:
    """Which publisher's which message (the payload itself where it has no header)."""
    try:
        head = _identity_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return payload
    return head.source, head.seq


def _cached(replies: Any) -> list[tuple[int, str, bytes]]:
    """Queue entries of replies from the publishers' caches. Not received live: logged at their stamp
    on the wall clock (never later than now)."""
    now, offset = time.time_ns(), time.time_ns() - time.monotonic_ns()
    out = []
    for reply in replies:
        if reply.ok is not None:
            payload = reply.ok.payload.to_bytes()
            out.append((min(now, _stamp(payload) + offset), str(reply.ok.key_expr), payload))
    return out


def _stamp(payload: bytes) -> int:
    try:
        return _identity_decoder.decode(payload).stamp_ns
    except (msgspec.DecodeError, msgspec.ValidationError):
        return 1 << 62


def run(cfg: Config, out_path: str | Path, duration_s: float | None = None) -> int:
    """The recorder process. Returns 0, or 1 when some messages could not be recorded."""
    # A file-size limit must surface as an I/O error (EFBIG), not kill the process.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    # Hand the GIL to Zenoh's callback thread quickly: the writer must never hold up reception.
    sys.setswitchinterval(GIL_SWITCH_S)
    with Node("recorder", cfg) as node:
        recorder = Recorder(node, cfg, Path(out_path))
        node.health_extra.append(recorder.health)
        node.install_signal_handlers()
        recorder.start()
        node.run_until_stopped(duration_s)
        recorder.drain()
        recorder.stop()
        incomplete = node.counters["drops"] or recorder.lost
    return 1 if incomplete else 0
