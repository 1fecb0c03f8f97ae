"""`exo record --recover FILE`: copy everything readable of a truncated recording (schemas, channels,
messages, metadata, attachments) into a new, finished MCAP file with a summary and an index."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from recorder.reader import ScanResult, scan
from shared.errors import ExoError


@dataclass
class RecoverSummary:
    source: Path
    output: Path
    messages: int
    channels: int
    metadata: int
    attachments: int
    complete: bool  # the source had a footer (nothing needed recovering)
    stopped_by: str | None  # the error at the truncated tail

    def describe(self) -> str:
        state = "complete" if self.complete else f"truncated ({self.stopped_by or 'end of file'})"
        return (f"{self.source}: {state}; recovered {self.messages} messages on {self.channels} channels, "
                f"{self.metadata} metadata, {self.attachments} attachments -> {self.output}")


class NothingToRecoverError(ExoError, ValueError):
    """The source holds no complete message: there is nothing to salvage."""


def default_output(source: Path) -> Path:
    return source.with_name(f"{source.stem}-recovered{source.suffix}")


def recover(source: str | Path, output: str | Path | None = None) -> RecoverSummary:
    source = Path(source)
    output = Path(output) if output else default_output(source)
    if output.resolve() == source.resolve():
        raise ValueError("--recover needs an output different from the damaged file")
    found = ScanResult()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    count = 0
    tmp = output.with_name(f".{output.name}.tmp")  # renamed when finished: no half-written output
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="exo-hlc recover")
            for channel, message in scan(source, found):
                if channel.id not in channel_ids:
                    schema_id = 0
                    if channel.schema_id:
                        schema = found.schemas[channel.schema_id]
                        if schema.id not in schema_ids:
                            schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                        schema_id = schema_ids[schema.id]
                    channel_ids[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
                    )
                writer.add_message(channel_ids[channel.id], log_time=message.log_time, data=message.data,
                                   publish_time=message.publish_time, sequence=message.sequence)
                count += 1
            for record in found.metadata:
                writer.add_metadata(record.name, dict(record.metadata))
            writer.add_metadata("recovered", {"source": str(source), "complete": str(found.complete).lower(),
                                              "stopped_by": found.error or ""})
            for att in found.attachments:
                writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
            writer.finish()
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if not count:
        tmp.unlink()
        why = "a finished file" if found.complete else f"cut before its first message: {found.error or 'end of file'}"
        raise NothingToRecoverError(f"{source}: no message to recover ({why})")
    os.replace(tmp, output)
    return RecoverSummary(source, output, count, len(channel_ids), len(found.metadata), len(found.attachments),
                          found.complete, found.error)
