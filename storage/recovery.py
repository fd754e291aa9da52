"""Reading damaged recordings, and making them whole again.

A recording cut short (the server was killed) has every flushed chunk but no summary or footer.
`scan` reads records in file order as far as they go (storage.mcapfile, the export's reader
too); `recover` writes what it read into a new, complete MCAP file (indexes and summary rebuilt
by the writer) and keeps the damaged original beside it as `<name>.damaged`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from storage.layout import DataLayout
from storage.mcapfile import MAGIC, Channel, Message, Scan, read_records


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


def scan(path: Path) -> tuple[Scan, Iterator[tuple[Channel, Message]]]:
    """Read a recording record by record, good or damaged (storage.mcapfile.read_records): the
    scan, filled in as the iterator advances, and (channel, message) in file order. A damaged
    chunk costs its own messages; the read goes on after it."""
    return read_records(path)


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
                        name=schema.name, encoding=schema.encoding, data=schema.data
                    )
                channel_ids[channel.id] = writer.register_channel(
                    topic=channel.topic,
                    message_encoding=channel.message_encoding,
                    schema_id=schema_ids.get(channel.schema_id, 0),
                    metadata=dict(channel.metadata),
                )
            writer.add_message(
                channel_ids[channel.id],
                log_time=message.log_time,
                data=message.data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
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
    return Recovered(
        path=path,
        damaged=damaged,
        messages=info.messages,
        channels=len(channel_ids),
        damage=info.damage or "",
    )


def recover_directory(where: DataLayout | Path) -> list[Recovered]:
    """Make every unfinished recording readable again: those of a data folder (its layout), or
    those in a directory of recordings."""
    paths = (
        where.recordings() if isinstance(where, DataLayout) else sorted(Path(where).glob("*.mcap"))
    )
    return [recover(path) for path in paths if not is_complete(path)]
