"""The recorder process (`exo record`, started by `exo up`): every message on `exo/**` to MCAP.

Zenoh's callback thread copies the key and the payload bytes out of the sample, stamps them with
the wall clock and offers them to a `RecordQueue` (bounded in messages and bytes; when the writer
falls behind, raw CAN frames and health are thinned first and the keys that record what was
commanded are kept: recorder/queue.py). A writer thread does the rest, in batches. So the recorder
never slows the control path, and owns every byte it writes: what is refused is counted per key
(`drops`, `drops:<key>`) and reported (log warning + `exo/fault`). I/O errors (disk full,
unwritable directory) raise a fault too; the recorder keeps draining its queue, counts what it
could not write (`lost`) and retries a new file every `RETRY_S` seconds.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgspec

import shared
from recorder.queue import RecordQueue
from recorder.writer import RecordingWriter
from shared import keys
from shared.artifact import ModelLoadError, read_header
from shared.config import PROJECT_ROOT, Config, default_config_text
from shared.node import Node

FLUSH_S = 1.0  # longest time a message waits in an open chunk (bounds what a SIGKILL loses)
RETRY_S = 5.0  # after an I/O error, try a new file this often
REPORT_S = 1.0  # at most one drop/loss fault per this interval
IDLE_SLEEP_S = 0.005
GIL_SWITCH_S = 0.0005  # default 5 ms: long enough for Zenoh's buffers to overflow at 20 kmsg/s
BATCH = 512  # messages the writer takes from the queue at once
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
    for name in ("phase", "period", "trajectory"):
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


def recording_metadata(cfg: Config) -> dict[str, dict[str, str]]:
    return {
        "software": {"name": "exo-hlc", "version": shared.__version__, "git_commit": git_commit()},
        "config": {"json": msgspec.json.encode(msgspec.to_builtins(cfg)).decode(),
                   "sources": ", ".join(cfg.source_files)},
        "models": model_versions(cfg),
        "pilot": pilot_metadata(cfg),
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
        self.lost = 0  # accepted but not written because of an I/O error
        self.failing = False
        self._reported = {"drops": 0, "lost": 0, "gaps": 0}
        self._next_report = 0.0
        self._next_retry = 0.0
        self._last_flush = time.monotonic()

    # -- Zenoh thread: keep it tiny ------------------------------------------------------------
    def on_sample(self, sample: Any) -> None:
        if not self._accepting:
            return
        # Copied here, before the callback returns: the recorder owns what it writes, and holds
        # none of Zenoh's receive buffers while the writer is behind.
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        if not self._queue.offer(time.time_ns(), key, payload):
            self.node.count("drops")

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._open_first()
        self._accepting = True
        self.node.subscribe_raw(keys.EVERYTHING, self.on_sample)
        self._thread.start()

    def stop(self) -> None:
        """Stop accepting, write what is queued, finish the file (summary + footer)."""
        self._accepting = False
        self._done.set()
        self._thread.join()
        try:
            self.writer.close()
        except OSError as exc:
            self._io_failed("finish", exc)
        self._report()
        self.node.log.info("recording finished", files=len(self.writer.paths), written=self.written,
                           drops=self.node.counters["drops"], lost=self.lost, bytes=self.writer.bytes_written)

    def health(self) -> dict[str, Any]:
        queue = self._queue
        counters = {"written": self.written, "lost": self.lost, "bytes": self.writer.bytes_written,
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
            batch = queue.take(BATCH)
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
            for log_time_ns, key, payload in batch:
                self._write(log_time_ns, key, payload)
            now = time.monotonic()
            if now >= next_check:
                next_check = now + 0.1
                self._housekeeping(now)

    def _write(self, log_time_ns: int, key: str, payload: bytes) -> None:
        if not self.writer.is_open:
            self.lost += 1
            return
        try:
            self.writer.write(log_time_ns, key, payload)
        except OSError as exc:
            self.lost += 1
            self._io_failed("write", exc)
            return
        self.written += 1
        if self.writer.rotate_due():
            try:
                self.node.log.info("rotated", path=str(self.writer.rotate()))
            except OSError as exc:
                self._io_failed("rotate", exc)

    def _housekeeping(self, now: float) -> None:
        if self.writer.is_open and now - self._last_flush >= FLUSH_S:
            self._last_flush = now
            try:
                self.writer.flush()
            except OSError as exc:
                self._io_failed("flush", exc)
        if not self.writer.is_open and now >= self._next_retry and not self._done.is_set():
            self._next_retry = now + RETRY_S
            try:
                path = self.writer.open_next()
                self.failing = False
                self.node.fault("record_write_failed", f"recording again to {path}", severity="warning",
                                active=False)
            except OSError as exc:
                self._io_failed("open", exc)
        if now >= self._next_report:
            self._report()

    def _io_failed(self, action: str, exc: OSError) -> None:
        path = self.writer.current_path or (self.writer.paths[-1] if self.writer.paths else self.writer.first_path)
        self.writer.abandon()
        self.failing = True
        self._next_retry = time.monotonic() + RETRY_S
        self.node.count("io_errors")
        self.node.fault(
            "record_write_failed",
            f"cannot {action} {path}: {exc.strerror or exc}; messages are being lost, retrying every {RETRY_S:.0f} s",
            severity="warning",
        )

    def _thinned_summary(self) -> str:
        by_key = sorted(self._queue.refused_by_key().items(), key=lambda kv: -kv[1])
        return ", ".join(f"{k} {n}" for k, n in by_key[:4]) + (", ..." if len(by_key) > 4 else "")

    def _report(self) -> None:
        """New drops and losses, loudly, at most once per REPORT_S."""
        self._next_report = time.monotonic() + REPORT_S
        for what, total, why in (("drops", self.node.counters["drops"], "queue full: " + self._thinned_summary()),
                                 ("lost", self.lost, "write failed")):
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
        recorder.stop()
        incomplete = node.counters["drops"] or recorder.lost
    return 1 if incomplete else 0
