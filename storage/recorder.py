"""The session recording: one MCAP file per session with every frame, event, prompt and answer.

The `mcap` writer has no context manager and a forgotten `finish()` leaves a file without its
summary, so `Recorder` is one. Times are integer nanoseconds on the server's reference clock:
`log_time` = when the server received the message, `publish_time` = the client's capture time
mapped to the server clock. Channel list: docs/recording.md.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer
from pydantic_core import to_json

from protocol.engine import EFFECT_ADAPTER, EVENT_ADAPTER
from protocol.messages import (
    STREAM_DATA, AnswerMsg, ClockReport, PromptMsg, RobotStatusMsg, StreamKind,
)
from storage import foxglove

PROFILE = "sean-together"
FORMAT_VERSION = "1"

# pydantic-core's Rust encoder: four times faster than json's on our frames, and it writes
# NaN/inf as null where json would write invalid JSON.
_DUMPS = to_json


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
    # Every robot_status of the robot client (docs/robot.md), with the server's receive time.
    "/robot/status": ("sean_together.RobotStatus", {
        "type": "object",
        "properties": {**RobotStatusMsg.model_json_schema()["properties"],
                       "received_at": {"type": "integer", "description": "server clock (ns)"}},
    }),
    "/session/notes": ("sean_together.Note", {
        "type": "object", "properties": {"text": {"type": "string"}, "kind": {"type": "string"}},
    }),
    # Foxglove's well-known schemas, derived from the channels above, for its 3D and Log panels.
    "/foxglove/tf": ("foxglove.FrameTransform", foxglove.FrameTransform.model_json_schema()),
    "/foxglove/pedestrians": ("foxglove.PosesInFrame", foxglove.PosesInFrame.model_json_schema()),
    "/foxglove/occupancy": ("foxglove.Grid", foxglove.Grid.model_json_schema()),
    "/foxglove/log": ("foxglove.Log", foxglove.Log.model_json_schema()),
}

CLOCK_SCHEMA = {
    "type": "object",
    "properties": {**ClockReport.model_json_schema()["properties"],
                   "received_at": {"type": "integer", "description": "server clock (ns)"}},
}

# Which of our streams also go to a Foxglove channel, and as what.
_FOXGLOVE_CHILD = {StreamKind.ROBOT_POSE: "robot", StreamKind.PARTICIPANT_POSE: "participant"}
# Foxglove copies of pose streams are for looking at: at most 30 per second (capture time) is
# smooth to the eye and keeps the copies off the ingest budget. Our own channels keep every frame.
FOXGLOVE_PERIOD_NS = 33_000_000


def stream_topic(name: str) -> str:
    return f"/world/{name}"


class Recorder:
    """Writes one session's MCAP file. Use as a context manager, or call `close()`."""

    def __init__(self, path: Path, *, metadata: dict[str, str], chunk_size: int = 256 * 1024,
                 flush_interval_s: float = 0.25):
        """`flush_interval_s`: the longest a message waits in memory before it is in the file
        (real seconds): a crash (kill -9) loses at most this much of what reached the server.
        The writer keeps its open chunk in memory; `flush()` closes it and writes it out."""
        self.path = Path(path)
        self._flush_interval = flush_interval_s
        self._last_flush = time.monotonic()
        self._dirty = False
        self._oldest: int | None = None  # monotonic ns of the oldest message not yet on disk
        self.flush_latencies: list[int] = []  # per flush: oldest message's wait, ns
        self._kinds: dict[str, StreamKind] = {}
        self._foxglove_last: dict[str, int] = {}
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

    def add_channel(self, topic: str, schema_name: str, schema: dict) -> None:
        """A JSON channel of the server's own (live prediction's /prediction/*)."""
        if topic not in self._channels:
            self._channels[topic] = self._channel(topic, schema_name, schema)

    @property
    def closed(self) -> bool:
        return self._closed

    def add_stream(self, name: str, kind: StreamKind) -> None:
        topic = stream_topic(name)
        self._kinds[name] = kind
        if topic not in self._channels:
            model = STREAM_DATA[kind]
            self._channels[topic] = self._channel(topic, f"sean_together.{model.__name__}",
                                                  model.model_json_schema())

    def write_frame(self, name: str, *, seq: int, log_time: int, publish_time: int,
                    data: dict[str, Any]) -> None:
        add = self._writer.add_message
        add(self._channels[stream_topic(name)], log_time=log_time, data=_DUMPS(data),
            publish_time=publish_time, sequence=seq)
        self.messages += 1
        kind = self._kinds[name]
        if kind in _FOXGLOVE_CHILD or kind is StreamKind.PEDESTRIANS:
            if publish_time - self._foxglove_last.get(name, -FOXGLOVE_PERIOD_NS) >= FOXGLOVE_PERIOD_NS:
                self._foxglove_last[name] = publish_time
                if kind is StreamKind.PEDESTRIANS:
                    message, topic = foxglove.poses_in_frame(data["agents"], publish_time), "/foxglove/pedestrians"
                else:
                    message = foxglove.frame_transform(_FOXGLOVE_CHILD[kind], data, publish_time)
                    topic = "/foxglove/tf"
                add(self._channels[topic], log_time=log_time, data=_DUMPS(message),
                    publish_time=publish_time, sequence=seq)
        elif kind is StreamKind.OCCUPANCY:
            add(self._channels["/foxglove/occupancy"], log_time=log_time,
                data=_DUMPS(foxglove.grid(data, publish_time)), publish_time=publish_time,
                sequence=seq)
        self._mark()

    def _mark(self) -> None:
        if not self._dirty:
            self._dirty = True
            self._oldest = time.monotonic_ns()

    def write(self, topic: str, *, log_time: int, message: dict[str, Any],
              publish_time: int | None = None) -> None:
        self._writer.add_message(self._channels[topic], log_time=log_time,
                                 data=_DUMPS(message),
                                 publish_time=log_time if publish_time is None else publish_time)
        self.messages += 1
        self._mark()

    def write_log(self, text: str, *, log_time: int, stamp: int | None = None,
                  warning: bool = False) -> None:
        """A line for Foxglove's Log panel (protocol events, prompts, answers, notes); `stamp`
        is when it happened if that differs from when it was logged (log_time)."""
        stamp = log_time if stamp is None else stamp
        self.write("/foxglove/log", log_time=log_time, publish_time=stamp, message=foxglove.log(
            text, stamp, level=foxglove.WARNING if warning else foxglove.INFO))

    def write_clock(self, client: str, *, log_time: int, message: dict[str, Any]) -> None:
        """Each clock estimate of a client, on /clock/<client>, so mapping can be redone offline."""
        topic = f"/clock/{client}"
        if topic not in self._channels:
            self._channels[topic] = self._channel(topic, "sean_together.ClockEstimate", CLOCK_SCHEMA)
        self.write(topic, log_time=log_time, message={**message, "received_at": log_time})

    def maybe_flush(self) -> bool:
        """Flush when the oldest unflushed message has waited `flush_interval_s`."""
        if self._dirty and time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        if self._closed:
            return
        self._writer.flush()
        self._last_flush = time.monotonic()
        if self._dirty and self._oldest is not None:
            self.flush_latencies.append(time.monotonic_ns() - self._oldest)
            del self.flush_latencies[:-4096]
        self._dirty = False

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
