"""The session recording: one MCAP file per session with every frame, event, prompt and answer.

The `mcap` writer has no context manager and a forgotten `finish()` leaves a file without its
summary, so `Recorder` is one. Times are integer nanoseconds on the server's reference clock:
`log_time` = when the server received the message, `publish_time` = the client's capture time
mapped to the server clock. Channel list: docs/recording.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from protocol.engine import EFFECT_ADAPTER, EVENT_ADAPTER
from protocol.messages import STREAM_DATA, AnswerMsg, PromptMsg, StreamKind

PROFILE = "sean-together"
FORMAT_VERSION = "1"

_DUMPS = json.JSONEncoder(separators=(",", ":"), ensure_ascii=False).encode


def _schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


# Protocol channels: topic -> (schema name, JSON schema).
PROTOCOL_CHANNELS: dict[str, tuple[str, dict]] = {
    "/protocol/events": ("sean_together.EngineEvent", EVENT_ADAPTER.json_schema()),
    "/protocol/effects": ("sean_together.EngineEffect", EFFECT_ADAPTER.json_schema()),
    "/protocol/prompts": ("sean_together.Prompt", PromptMsg.model_json_schema()),
    "/protocol/answers": ("sean_together.Answer", {
        "type": "object",
        "properties": {
            **AnswerMsg.model_json_schema()["properties"],
            "tapped_at_server": {"type": "integer"},
            "received_at": {"type": "integer"},
            "role": {"type": "string"},
            "duplicate": {"type": "boolean"},
        },
    }),
    "/session/notes": ("sean_together.Note", {
        "type": "object", "properties": {"text": {"type": "string"}, "kind": {"type": "string"}},
    }),
}


def stream_topic(name: str) -> str:
    return f"/world/{name}"


class Recorder:
    """Writes one session's MCAP file. Use as a context manager, or call `close()`."""

    def __init__(self, path: Path, *, metadata: dict[str, str], chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"sean-together/{FORMAT_VERSION}")
        self._writer.add_metadata("session", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.messages = 0
        for topic, (schema_name, schema) in PROTOCOL_CHANNELS.items():
            self._channels[topic] = self._channel(topic, schema_name, schema)

    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=_schema_bytes(schema))
            self._schemas[schema_name] = schema_id
        return self._writer.register_channel(topic=topic, message_encoding="json",
                                             schema_id=schema_id)

    def add_stream(self, name: str, kind: StreamKind) -> None:
        topic = stream_topic(name)
        if topic not in self._channels:
            model = STREAM_DATA[kind]
            self._channels[topic] = self._channel(topic, f"sean_together.{model.__name__}",
                                                  model.model_json_schema())

    def has_stream(self, name: str) -> bool:
        return stream_topic(name) in self._channels

    def write_frame(self, name: str, *, seq: int, log_time: int, publish_time: int,
                    data: dict[str, Any]) -> None:
        self._writer.add_message(self._channels[stream_topic(name)], log_time=log_time,
                                 data=_DUMPS(data).encode(), publish_time=publish_time,
                                 sequence=seq)
        self.messages += 1

    def write(self, topic: str, *, log_time: int, message: dict[str, Any],
              publish_time: int | None = None) -> None:
        self._writer.add_message(self._channels[topic], log_time=log_time,
                                 data=_DUMPS(message).encode(),
                                 publish_time=log_time if publish_time is None else publish_time)
        self.messages += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
