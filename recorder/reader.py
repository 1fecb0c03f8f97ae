"""Reading recordings back, including files cut short by a crash (no summary, no footer).

`scan(path)` walks the file record by record with the mcap `StreamReader` and stops quietly at
the first incomplete record, so everything up to the last completed chunk comes back. Use it for
every tool (replay, report, offline re-run, recover): one code path for finished and crashed files.
"""

from __future__ import annotations

import collections
import io
import json
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import msgspec
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

# What a truncated or damaged tail raises inside the mcap reader.
_TRUNCATION_ERRORS = (
    McapError, EOFError, ValueError, KeyError, IndexError, UnicodeDecodeError, struct.error, zlib.error,
    zstandard.ZstdError, RuntimeError,
)


_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapError(f"unsupported chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise McapError("chunk decompressed to the wrong size")
    return data


def chunk_records(chunk: Chunk) -> list[Channel | Schema | Message]:
    """The records of one chunk. Same result as mcap's `breakup_chunk`, several times faster on
    messages (one `struct` call each instead of a stream read per field): readers of long
    recordings (offline re-run, report) spend most of their time here."""
    data = _decompress(chunk)
    out: list[Channel | Schema | Message] = []
    pos, size = 0, len(data)
    while pos < size:
        opcode, length = _RECORD.unpack_from(data, pos)
        pos += _RECORD.size
        end = pos + length
        if end > size:
            raise McapError("chunk record runs past the end of its chunk")
        if opcode == Opcode.MESSAGE:
            channel_id, sequence, log_time, publish_time = _MESSAGE.unpack_from(data, pos)
            out.append(Message(channel_id=channel_id, log_time=log_time, data=data[pos + _MESSAGE.size:end],
                               publish_time=publish_time, sequence=sequence))
        elif opcode == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(io.BytesIO(data[pos:end]))))
        elif opcode == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(io.BytesIO(data[pos:end]))))
        pos = end
    return out


@dataclass
class ScanResult:
    """What `scan` found besides the messages."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False  # the footer was reached: the file was finished properly
    error: str | None = None  # why reading stopped early, if it did


def scan(path: str | Path, result: ScanResult | None = None) -> Iterator[tuple[Channel, Message]]:
    """Yield `(channel, message)` in file order; fill `result` with schemas, channels, metadata,
    attachments and whether the file was complete. Never raises on a truncated tail."""
    result = result if result is not None else ScanResult()
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records
        while True:
            try:
                record = next(records)
                inner = chunk_records(record) if isinstance(record, Chunk) else [record]
            except StopIteration:
                return
            except _TRUNCATION_ERRORS as exc:
                result.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            for item in inner:
                if isinstance(item, Message):
                    channel = result.channels.get(item.channel_id)
                    if channel is not None:
                        yield channel, item
                elif isinstance(item, Channel):
                    result.channels.setdefault(item.id, item)
                elif isinstance(item, Schema):
                    result.schemas.setdefault(item.id, item)
                elif isinstance(item, Metadata):
                    result.metadata.append(item)
                elif isinstance(item, Attachment):
                    result.attachments.append(item)
                elif isinstance(item, Footer):
                    result.complete = True


@dataclass
class RecordedMessage:
    log_time_ns: int  # receive wall time
    publish_time_ns: int  # the message's own stamp_ns (sender's CLOCK_MONOTONIC)
    key: str
    data: bytes
    sequence: int


def read_all(path: str | Path) -> tuple[list[RecordedMessage], ScanResult]:
    """Every readable message of one file, sorted by log time (stable), and what `scan` found."""
    result = ScanResult()
    messages = [
        RecordedMessage(m.log_time, m.publish_time, ch.topic, m.data, m.sequence) for ch, m in scan(path, result)
    ]
    messages.sort(key=lambda m: m.log_time_ns)
    return messages, result


def metadata_dict(result: ScanResult) -> dict[str, dict[str, str]]:
    """Metadata records by name (the first of each name)."""
    out: dict[str, dict[str, str]] = {}
    for record in result.metadata:
        out.setdefault(record.name, dict(record.metadata))
    return out


def wall_minus_monotonic_ns(result: ScanResult) -> int | None:
    """The clock offset the recorder stored, to put `stamp_ns` on the wall clock of `log_time`."""
    value = metadata_dict(result).get("recording", {}).get("wall_minus_monotonic_ns")
    return int(value) if value is not None else None


def channel_schema(result: ScanResult, channel: Channel) -> dict | None:
    schema = result.schemas.get(channel.schema_id)
    return json.loads(schema.data) if schema is not None and schema.data else None


class _Identity(msgspec.Struct):
    """The header fields that identify a message (unknown fields ignored)."""

    source: str = ""
    seq: int | None = None
    stamp_ns: int | None = None


_identity = msgspec.json.Decoder(_Identity)


@dataclass
class SeqGap:
    """Messages of one publisher missing from a recording: seq `first`..`last` on `key`."""

    key: str
    source: str
    first: int
    last: int

    @property
    def count(self) -> int:
        return self.last - self.first + 1


@dataclass
class SeqCheck:
    """One pass over the messages of a recording in file order (the files of a series one after the
    other): which are copies and which `seq` are missing, per key and publisher (`source`).

    A recorder that restarts writes again what the publishers' caches still held, part of which its
    predecessor had written, and a message fetched again after a loss in transport comes after newer
    ones: a message whose seq and stamp are both not newer than the newest of its publisher seen so
    far fills a gap when its seq is missing, else it is a copy. A lower seq with a newer stamp is a
    restarted publisher (its numbering starts again at 0). Messages without a seq are never copies."""

    copies: collections.Counter[str] = field(default_factory=collections.Counter)
    _newest: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)
    _missing: dict[tuple[str, str], list[list[int]]] = field(default_factory=dict)  # [first, last] ranges

    @property
    def gaps(self) -> list[SeqGap]:
        return [SeqGap(key, source, first, last) for (key, source), ranges in self._missing.items()
                for first, last in ranges]

    def keep(self, key: str, source: str, seq: int | None, stamp_ns: int | None) -> bool:
        """Whether to keep this message (False: a copy of one already seen)."""
        if not isinstance(seq, int) or not isinstance(stamp_ns, int):
            return True
        newest = self._newest.get((key, source))
        if newest is not None:
            last_seq, last_stamp = newest
            if seq <= last_seq and stamp_ns <= last_stamp:
                if self._fill((key, source), seq):
                    return True
                self.copies[key] += 1
                return False
            if seq > last_seq + 1:
                self._missing.setdefault((key, source), []).append([last_seq + 1, seq - 1])
            elif seq <= last_seq and seq > 0:  # restarted publisher: its first messages are missing
                self._missing.setdefault((key, source), []).append([0, seq - 1])
        self._newest[(key, source)] = (seq, stamp_ns)
        return True

    def _fill(self, who: tuple[str, str], seq: int) -> bool:
        ranges = self._missing.get(who, [])
        for i, (first, last) in enumerate(ranges):
            if first <= seq <= last:
                ranges[i:i + 1] = [r for r in ([first, seq - 1], [seq + 1, last]) if r[0] <= r[1]]
                return True
        return False

    def keep_payload(self, key: str, data: bytes) -> bool:
        try:
            head = _identity.decode(data)
        except (msgspec.DecodeError, msgspec.ValidationError):
            return True
        return self.keep(key, head.source, head.seq, head.stamp_ns)

    def gaps_by_key(self) -> dict[str, int]:
        out: collections.Counter[str] = collections.Counter()
        for gap in self.gaps:
            out[gap.key] += gap.count
        return dict(sorted(out.items()))


def read_series(paths: list[str | Path]) -> tuple[list[RecordedMessage], SeqCheck]:
    """The messages of one recording's files (a series: rotations and restarts), without copies,
    in receive-time order (stable), and what the seq check found."""
    check = SeqCheck()
    messages: list[RecordedMessage] = []
    for path in paths:
        for ch, m in scan(path):
            # A malformed payload's header is not the publisher's numbering: always kept.
            if ch.metadata.get("malformed") == "true" or check.keep_payload(ch.topic, m.data):
                messages.append(RecordedMessage(m.log_time, m.publish_time, ch.topic, m.data, m.sequence))
    messages.sort(key=lambda m: m.log_time_ns)
    return messages, check


def unheard_in_recorder(results: list[ScanResult]) -> list[str]:
    """The processes whose final health the recorder did not hear before it finished a file (its
    `record_unheard` metadata, all files): their last second may be missing (docs/recording.md)."""
    names: set[str] = set()
    for result in results:
        for record in result.metadata:
            if record.name == "record_unheard":
                names.update(n for n in record.metadata.get("processes", "").split(",") if n)
    return sorted(names)


def lost_in_recorder(results: list[ScanResult]) -> dict[str, int]:
    """Per key, what the recorder could not record (its `record_lost` metadata records, all files)."""
    out: collections.Counter[str] = collections.Counter()
    for result in results:
        for record in result.metadata:
            if record.name == "record_lost":
                out.update({k: int(v) for k, v in record.metadata.items() if not k.startswith("@")})
    return dict(sorted(out.items()))
