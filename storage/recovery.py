"""Reading damaged recordings, and making them whole again.

A recording cut short (the server was killed) has every flushed chunk but no summary or footer.
`scan` reads records in file order until the damage; `recover` writes what it read into a new,
complete MCAP file (indexes and summary rebuilt by the writer) and keeps the damaged original
beside it as `<name>.damaged`.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

MAGIC = b"\x89MCAP0\r\n"


def is_complete(path: Path) -> bool:
    """A finished MCAP file starts and ends with the magic bytes."""
    try:
        with open(path, "rb") as handle:
            if handle.read(len(MAGIC)) != MAGIC:
                return False
            handle.seek(-len(MAGIC), os.SEEK_END)
            return handle.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


@dataclass
class Scan:
    """What a linear read of a recording found."""

    complete: bool = False
    damage: str | None = None  # why the read stopped early
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    messages: int = 0


def scan(path: Path) -> tuple[Scan, Iterator[tuple[Channel, Message]]]:
    """Read a recording record by record, good or damaged. Returns the scan (filled in as the
    iterator advances) and an iterator over (channel, message) in file order."""
    result = Scan()

    def messages() -> Iterator[tuple[Channel, Message]]:
        with open(path, "rb") as handle:
            reader = StreamReader(handle, validate_crcs=True)
            try:
                for record in reader.records:
                    if isinstance(record, Message):
                        result.messages += 1
                        yield result.channels[record.channel_id], record
                    elif isinstance(record, Channel):
                        result.channels[record.id] = record
                    elif isinstance(record, Schema):
                        result.schemas[record.id] = record
                    elif isinstance(record, Metadata):
                        result.metadata.append(record)
                    elif isinstance(record, Header):
                        result.profile, result.library = record.profile, record.library
                    elif isinstance(record, Footer):
                        result.complete = True
            except (McapError, ValueError, KeyError, EOFError, OSError, struct.error) as exc:
                result.damage = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        if not result.complete and result.damage is None:
            result.damage = "the file ends without a footer"

    return result, messages()


@dataclass(frozen=True)
class Recovered:
    path: Path
    damaged: Path
    messages: int
    channels: int
    damage: str


def recover(path: Path) -> Recovered:
    """Rewrite a damaged recording as a complete file at `path`; the original becomes
    `<path>.damaged`. Messages after the damage point (at most the unflushed tail) are lost."""
    path = Path(path)
    tmp = path.with_name(path.name + ".recovering")
    info, stream = scan(path)
    with open(tmp, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        started = False
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        metadata_written = 0
        for channel, message in stream:
            if not started:
                writer.start(profile=info.profile, library=info.library or "sean-together")
                started = True
            for meta in info.metadata[metadata_written:]:
                writer.add_metadata(meta.name, dict(meta.metadata))
            metadata_written = len(info.metadata)
            if channel.id not in channel_ids:
                if channel.schema_id and channel.schema_id not in schema_ids:
                    schema = info.schemas[channel.schema_id]
                    schema_ids[channel.schema_id] = writer.register_schema(
                        name=schema.name, encoding=schema.encoding, data=schema.data)
                channel_ids[channel.id] = writer.register_channel(
                    topic=channel.topic, message_encoding=channel.message_encoding,
                    schema_id=schema_ids.get(channel.schema_id, 0), metadata=dict(channel.metadata))
            writer.add_message(channel_ids[channel.id], log_time=message.log_time,
                               data=message.data, publish_time=message.publish_time,
                               sequence=message.sequence)
        if not started:
            writer.start(profile=info.profile, library=info.library or "sean-together")
        for meta in info.metadata[metadata_written:]:
            writer.add_metadata(meta.name, dict(meta.metadata))
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    damaged = path.with_name(path.name + ".damaged")
    os.replace(path, damaged)
    os.replace(tmp, path)
    return Recovered(path=path, damaged=damaged, messages=info.messages,
                     channels=len(channel_ids), damage=info.damage or "")


def recover_directory(directory: Path) -> list[Recovered]:
    """Make every unfinished recording in `directory` readable again."""
    return [recover(path) for path in sorted(Path(directory).glob("*.mcap"))
            if not is_complete(path)]
