"""Reading recordings back, including files cut short by a crash (no summary, no footer).

`scan(path)` walks the file record by record with the mcap `StreamReader` and stops quietly at
the first incomplete record, so everything up to the last completed chunk comes back. Use it for
every tool (replay, report, offline re-run, recover): one code path for finished and crashed files.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

# What a truncated or damaged tail raises inside the mcap reader.
_TRUNCATION_ERRORS = (
    McapError, EOFError, ValueError, KeyError, IndexError, UnicodeDecodeError, struct.error, zlib.error,
    zstandard.ZstdError, RuntimeError,
)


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
        reader = StreamReader(f, record_size_limit=1 << 30)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except _TRUNCATION_ERRORS as exc:
                result.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                return
            if isinstance(record, Message):
                channel = result.channels.get(record.channel_id)
                if channel is not None:
                    yield channel, record
            elif isinstance(record, Channel):
                result.channels.setdefault(record.id, record)
            elif isinstance(record, Schema):
                result.schemas.setdefault(record.id, record)
            elif isinstance(record, Metadata):
                result.metadata.append(record)
            elif isinstance(record, Attachment):
                result.attachments.append(record)
            elif isinstance(record, Footer):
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
