"""MCAP writing: one channel per key, JSON payloads stored verbatim, JSON Schemas from the typed
structs, chunked + compressed, rotated by size and time, and crash-safe.

Crash safety: the mcap `Writer` only touches the stream when a chunk is complete (and for metadata,
attachments and the summary), and `_DirectFile` hands every such write straight to the OS (no
user-space buffer), so a process killed at any moment leaves a file that is valid up to its last
completed chunk. `flush()` closes the chunk in progress; the recorder calls it every second, so at
most about a second of messages is lost to a SIGKILL (and fetched again from the publishers' caches by
the restarted recorder: docs/recording.md, "Nothing lost").

A failed write loses the whole chunk in progress (the reader stops at its incomplete record): the
writer keeps every message it has not yet seen reach the OS in a completed chunk (`unpersisted`), so
the recorder writes them again into the next file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
from mcap.data_stream import RecordBuilder
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from shared.config import RecordConfig
from shared.messages import Message, PayloadError, decode, json_schema, message_type

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
PROFILE = ""  # no ROS profile: plain JSON messages with JSON Schemas (what Foxglove reads)
MALFORMED_METADATA = {"malformed": "true"}

# Keys outside the contract, and payloads that violate their key's schema, still get recorded
# (no data lost) on a channel with this permissive schema.
PERMISSIVE_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "untyped",
    "description": "payload outside the message contract, stored verbatim",
}


class _Header(msgspec.Struct):
    """The header fields of any message, read leniently (unknown fields ignored)."""

    stamp_ns: int = 0
    seq: int = 0


_header_decoder = msgspec.json.Decoder(_Header)


class _DirectFile:
    """A write-through file for the mcap Writer: every write reaches the OS before it returns."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            self._pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass  # nothing buffered here

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def rotated_path(first: Path, index: int) -> Path:
    """`run.mcap`, then `run-001.mcap`, `run-002.mcap`, ... for the rotated files."""
    return first if index == 0 else first.with_name(f"{first.stem}-{index:03d}{first.suffix}")


def existing_run_id(first: Path) -> str | None:
    """The run id stored in an existing first file of a series (its metadata precedes any message)."""
    if not first.is_file():
        return None
    from recorder.reader import ScanResult, metadata_dict, scan

    found = ScanResult()
    with contextlib.suppress(OSError):
        next(scan(first, found), None)
    return metadata_dict(found).get("recording", {}).get("run_id") or None


class _PackedRecord:
    """A summary record already serialised: `write` appends its bytes (what the record would write)."""

    __slots__ = ("data",)

    def __init__(self, record: Any) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self.data = builder.end()

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class _CompactIndexWriter(Writer):
    """mcap's `Writer` keeps a `ChunkIndex` per chunk until `finish()` writes the summary, each with a
    dict of its channels' message-index offsets: ~5 KB of Python objects per chunk at ~60 channels,
    about 1 MB a minute at the loop's rate (the recorder's slow RSS creep, issue 23). Packed right away
    into the bytes the summary will hold (~0.7 KB): the file is byte-for-byte the same."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._packed = 0
        self._indexes: list[Any] | None = getattr(self, "_Writer__chunk_indices", None)  # None: mcap changed

    def pack_chunk_indexes(self) -> None:
        indexes = self._indexes
        if indexes is None:
            return
        for i in range(self._packed, len(indexes)):
            indexes[i] = _PackedRecord(indexes[i])
        self._packed = len(indexes)


class _Channels:
    """Schema and channel ids of one open file, registered on first use of a key."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._schemas: dict[str, int] = {}
        self._typed: dict[str, tuple[int, type[Message] | None]] = {}
        self._untyped: dict[str, int] = {}

    def _schema(self, name: str, schema: dict[str, Any]) -> int:
        if name not in self._schemas:
            data = json.dumps(schema, separators=(",", ":")).encode()
            self._schemas[name] = self._writer.register_schema(name, SchemaEncoding.JSONSchema, data)
        return self._schemas[name]

    def typed(self, key: str) -> tuple[int, type[Message] | None]:
        """(channel id, message type) for `key`; the type is None for keys outside the contract."""
        found = self._typed.get(key)
        if found is None:
            cls = message_type(key)
            if cls is None:
                found = (self.untyped(key, {}), None)
            else:
                schema_id = self._schema(f"exo.{cls.__name__}", json_schema(cls))
                found = (self._writer.register_channel(key, MessageEncoding.JSON, schema_id), cls)
            self._typed[key] = found
        return found

    def untyped(self, key: str, metadata: dict[str, str]) -> int:
        """The permissive channel of `key` (malformed payloads of a typed key: marked as such)."""
        if key not in self._untyped:
            schema_id = self._schema("exo.untyped", PERMISSIVE_SCHEMA)
            self._untyped[key] = self._writer.register_channel(key, MessageEncoding.JSON, schema_id, metadata)
        return self._untyped[key]


class RecordingWriter:
    """Writes `(log_time_ns, key, payload)` to `first_path`, rotating into `-001`, `-002`, ... files.

    Every file is self-contained: its own schemas, channels, metadata and attachments. I/O errors
    (disk full, unwritable directory) propagate as `OSError`; call `abandon()` then `open_next()`.
    """

    def __init__(
        self,
        first_path: Path,
        cfg: RecordConfig,
        metadata: dict[str, dict[str, str]],
        attachments: list[tuple[str, str, bytes]],
        clock: Callable[[], tuple[int, int]] = lambda: (time.time_ns(), time.monotonic_ns()),
        keep_existing: bool = False,
        run_id: str | None = None,
    ) -> None:
        self.first_path = Path(first_path)
        # The recorder process never overwrites: restarted after a crash (same --out), it goes on
        # with the next free file of the series instead of truncating what its predecessor wrote.
        self.keep_existing = keep_existing
        # One id for every file of a series (`exo report` groups files into runs by it); a recorder
        # restarted onto an existing series continues that series' run.
        self.run_id = run_id or (existing_run_id(self.first_path) if keep_existing else None) or uuid.uuid4().hex
        self.cfg = cfg
        self.metadata, self.attachments, self._clock = metadata, attachments, clock
        self.paths: list[Path] = []  # every file started, in order
        self.closed_bytes = 0  # bytes of files already finished or abandoned
        # gaps: messages missing from a publisher's seq sequence (lost upstream: in transport or here)
        self.counts = {"malformed": 0, "outside_contract": 0, "unparsed": 0, "gaps": 0}
        self._last_seq: dict[tuple[str, str], tuple[int, int]] = {}  # newest (seq, stamp) per publisher
        self.missing: list[tuple[str, str, int, int]] = []  # (key, source, first, last) of each new gap
        self._file: _DirectFile | None = None
        self._writer: _CompactIndexWriter | None = None
        self._channels: _Channels | None = None
        self._opened_at = 0.0
        self._unflushed = 0
        self._unpersisted: list[tuple[int, str, bytes]] = []
        self._in_file = self._notes = 0  # messages and notes (add_metadata) in the open file
        self._next_index = 0

    # -- files ---------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._writer is not None

    @property
    def current_path(self) -> Path | None:
        return self.paths[-1] if self._writer is not None else None

    @property
    def bytes_written(self) -> int:
        return self.closed_bytes + (self._file.tell() if self._file is not None else 0)

    def open_next(self) -> Path:
        """Start the next file of the series (the first one on the first call)."""
        path = rotated_path(self.first_path, self._next_index)
        self._next_index += 1
        while self.keep_existing and path.exists():
            path = rotated_path(self.first_path, self._next_index)
            self._next_index += 1
        if path.parent.exists() and not path.parent.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(path.parent))
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = _DirectFile(path)
        self.paths.append(path)
        try:
            self._start(path)
        except OSError:
            # Nothing of this file is usable (no message yet): leave no stub in the series.
            self._file.close()
            self._writer = self._file = self._channels = None
            self.paths.pop()
            self._next_index -= 1
            with contextlib.suppress(OSError):
                path.unlink()
            raise
        return path

    def _start(self, path: Path) -> None:
        self._writer = _CompactIndexWriter(
            self._file,  # type: ignore[arg-type]
            chunk_size=self.cfg.chunk_size_kb * 1024,
            compression=COMPRESSION[self.cfg.compression],
        )
        self._channels = _Channels(self._writer)
        self._opened_at = time.monotonic()
        self._writer.start(profile=PROFILE, library="exo-hlc recorder")
        wall_ns, mono_ns = self._clock()
        clock = {
            "run_id": self.run_id,
            "file_index": str(len(self.paths) - 1),
            "first_file": self.first_path.name,
            "start_wall_ns": str(wall_ns),
            "start_monotonic_ns": str(mono_ns),
            # log_time is wall time (receive), publish_time is the sender's CLOCK_MONOTONIC:
            # wall = monotonic + offset.
            "wall_minus_monotonic_ns": str(wall_ns - mono_ns),
            "start_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(wall_ns / 1e9)),
        }
        self._writer.add_metadata("recording", clock)
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        for name, media_type, data in self.attachments:
            self._writer.add_attachment(wall_ns, wall_ns, name, media_type, data)
        self._unflushed = 0
        self._unpersisted = []
        self._in_file = self._notes = 0

    def close(self) -> None:
        """Finish the open file (summary, footer), if any. A rotated file that got no message and no
        note (the series rotated on its last message) is removed: no file of a series is empty."""
        if self._writer is None:
            return
        writer, file = self._writer, self._file
        self._writer = self._file = self._channels = None
        empty = self._in_file == 0 and self._notes == 0 and len(self.paths) > 1
        try:
            writer.finish()
            file.fsync()  # type: ignore[union-attr]
        finally:
            self.closed_bytes += file.tell()  # type: ignore[union-attr]
            file.close()  # type: ignore[union-attr]
        if empty:
            try:
                self.paths[-1].unlink()
            except OSError:
                return  # kept: an empty file is clutter, not an error
            self.paths.pop()
            self._next_index -= 1

    def abandon(self) -> None:
        """Drop the open file after an I/O error: it stays readable up to its last chunk."""
        if self._file is not None:
            self.closed_bytes += self._file.tell()
            with contextlib.suppress(OSError):
                self._file.close()
        self._writer = self._file = self._channels = None

    def take_unpersisted(self) -> list[tuple[int, str, bytes]]:
        """The messages given to `write` since the last chunk reached the OS, oldest first (after an
        I/O error: what the failed file does not hold), and forget them."""
        out, self._unpersisted = self._unpersisted, []
        return out

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        assert self._writer is not None, "no open file"
        self._writer.add_metadata(name, data)
        self._notes += 1

    def rotate_due(self) -> bool:
        if self._file is None:
            return False
        too_big = self._file.tell() >= self.cfg.rotate_size_mb * 1024 * 1024
        too_old = time.monotonic() - self._opened_at >= self.cfg.rotate_minutes * 60.0
        return too_big or too_old

    def rotate(self) -> Path:
        self.close()
        return self.open_next()

    # -- messages ------------------------------------------------------------------------------
    def write(self, log_time_ns: int, key: str, payload: bytes) -> None:
        """Record one sample. A payload that violates its key's schema goes to the key's
        permissive channel (metadata `malformed=true`), so every message matches its channel."""
        assert self._writer is not None and self._channels is not None, "no open file"
        channel_id, cls = self._channels.typed(key)
        header: Any = None
        if cls is not None:
            try:
                header = decode(cls, payload)
            except PayloadError:
                self.counts["malformed"] += 1
                channel_id = self._channels.untyped(key, MALFORMED_METADATA)
            else:
                self._check_sequence(key, header.source, header.seq, header.stamp_ns)
        else:
            self.counts["outside_contract"] += 1
        if header is None:
            try:
                header = _header_decoder.decode(payload)
            except (msgspec.DecodeError, msgspec.ValidationError):
                self.counts["unparsed"] += 1
                header = _Header()
        self._unpersisted.append((log_time_ns, key, payload))
        written = self._file.tell()  # type: ignore[union-attr]
        self._writer.add_message(
            channel_id,
            log_time=log_time_ns,
            data=payload,
            publish_time=max(0, header.stamp_ns),
            sequence=header.seq & 0xFFFFFFFF,
        )
        if self._file.tell() != written:  # type: ignore[union-attr]
            self._unpersisted = []  # a chunk with every message so far reached the OS
            self._writer.pack_chunk_indexes()
        self._unflushed += 1
        self._in_file += 1

    def _check_sequence(self, key: str, source: str, seq: int, stamp_ns: int) -> None:
        last = self._last_seq.get((key, source))
        if last is not None and seq <= last[0] and stamp_ns <= last[1]:
            return  # an older message, fetched again (fills a gap or is a copy)
        if last is not None and seq > last[0] + 1:
            self.counts["gaps"] += seq - last[0] - 1
            self.missing.append((key, source, last[0] + 1, seq - 1))
        self._last_seq[(key, source)] = (seq, stamp_ns)  # a restarted publisher starts again at 0: no gap

    def flush(self) -> None:
        """Close the chunk in progress so it is on disk (crash safety for slow streams)."""
        if self._writer is not None and self._unflushed:
            self._writer.flush()
            self._writer.pack_chunk_indexes()
            self._unflushed = 0
            self._unpersisted = []
