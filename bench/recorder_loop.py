"""What recording costs the event loop: CPU time on the caller's thread, per frame and per call.

N sessions (10) of VR-shaped frames at the VR rate (one batch every 50 ms, a protocol event
flushed at once every second), recorded two ways in the same run:

  on the loop  the recorder as it was before its writer thread (the same frames, Foxglove
               copies and encoding, through the `mcap` package's Writer): every message added
               on the loop, the chunk compressed and written on the loop at each 0.25 s
               flush, at every protocol event and whenever it fills
  Recorder     storage.recorder: records appended on the loop, chunks compressed and written
               by its writer thread (a protocol event's flush writes what is left itself)

Measured with the loop thread's own CPU clock (time.thread_time), so a busy machine inflates it
little and the writer thread's work is not counted: CPU per frame on the loop, and the longest
single call (a batch, a periodic flush, an event's flush). The files are checked afterwards.

Run: .venv/bin/python bench/recorder_loop.py [--sessions 10] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from clients.simulator.load import STREAMS, TICK_NS, tick_frames
from protocol.messages import StreamKind
from storage.recorder import PROTOCOL_CHANNELS, Recorder

BATCH_TICKS = 3  # 50 ms of frames per batch, as the simulator sends them
EVENT_EVERY_S = 1.0


class WriterOnLoop(Recorder):
    """The recorder as it was before its writer thread: the same frames, Foxglove copies and
    encoding, but every message goes through the `mcap` Writer on the loop, and each flush
    compresses and writes the chunk there."""

    def __init__(self, path: Path, *, metadata: dict[str, str], flush_interval_s: float = 0.25):
        self.path, self._flush_interval, self._last_flush = path, flush_interval_s, 0.0
        self._kinds, self._foxglove_last, self._schemas, self._channels = {}, {}, {}, {}
        self._closed, self.messages, self._count = False, 0, 0
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._mcap = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._mcap.start(profile="sean-together", library="bench")
        self._mcap.add_metadata("session", metadata)
        for topic, (schema_name, schema) in PROTOCOL_CHANNELS.items():
            self._channels[topic] = self._channel(topic, schema_name, schema)

    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._mcap.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
        return self._mcap.register_channel(
            topic=topic, message_encoding="json", schema_id=self._schemas[schema_name]
        )

    def _add(
        self, channel_id: int, log_time: int, publish_time: int, sequence: int, data: bytes
    ) -> None:
        self._mcap.add_message(
            channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence
        )
        self._count += 1

    def maybe_flush(self) -> bool:
        if self._count and time.monotonic() - self._last_flush >= self._flush_interval:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        self._mcap.flush()
        self._last_flush, self._count = time.monotonic(), 0

    def close(self) -> None:
        self._mcap.finish()
        self._file.close()


def opener(kind: type[Recorder]):
    def open_recorder(path: Path) -> Recorder:
        recorder = kind(path, metadata={"bench": "recorder_loop"})
        for name, stream_kind in STREAMS:
            recorder.add_stream(name, StreamKind(stream_kind))
        return recorder

    return open_recorder


async def session(recorder, seconds: float, calls: dict[str, list[float]]) -> int:
    seqs = {name: 0 for name, _ in STREAMS}
    t = time.time_ns()
    loop = asyncio.get_running_loop()
    start = next_at = loop.time()
    next_event, frames = start + EVENT_EVERY_S, 0
    clock = time.thread_time
    while loop.time() - start < seconds:
        batch = []
        for _ in range(BATCH_TICKS):
            batch += tick_frames(seqs, t)
            t += TICK_NS
        c0 = clock()
        for frame in batch:
            recorder.write_frame(
                frame["stream"],
                seq=frame["seq"],
                log_time=t,
                publish_time=frame["t"],
                data=frame["data"],
            )
        recorder.maybe_flush()
        calls["batch"].append(clock() - c0)
        frames += len(batch)
        if loop.time() >= next_event:
            next_event += EVENT_EVERY_S
            c0 = clock()
            recorder.write("/protocol/events", log_time=t, message={"kind": "tick", "at": t})
            recorder.flush()
            calls["event"].append(clock() - c0)
        next_at += BATCH_TICKS * TICK_NS / 1e9
        await asyncio.sleep(max(0.0, next_at - loop.time()))
    return frames


async def measure(make, directory: Path, sessions: int, seconds: float) -> dict:
    recorders = [make(directory / f"s{i}.mcap") for i in range(sessions)]
    calls: dict[str, list[float]] = {"batch": [], "event": []}
    frames = sum(await asyncio.gather(*(session(r, seconds, calls) for r in recorders)))
    for recorder in recorders:
        recorder.close()
    recorded = 0
    for i in range(sessions):
        with open(directory / f"s{i}.mcap", "rb") as handle:
            recorded += sum(
                1
                for _, channel, _ in make_reader(handle).iter_messages()
                if channel.topic.startswith("/world/")
            )
    loop_cpu = sum(calls["batch"]) + sum(calls["event"])
    return {
        "frames": frames,
        "recorded": recorded,
        "per_frame_us": loop_cpu / frames * 1e6,
        "batch_p99_ms": _p99(calls["batch"]) * 1e3,
        "batch_max_ms": max(calls["batch"]) * 1e3,
        "event_median_ms": statistics.median(calls["event"]) * 1e3,
        "event_max_ms": max(calls["event"]) * 1e3,
    }


def _p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(0.99 * (len(ordered) - 1)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    print(f"{args.sessions} sessions, {args.seconds:.0f} s, {360} frames/s each; loop-thread CPU")
    print(
        f"{'':>13} {'us/frame':>9} {'batch p99':>10} {'batch max':>10} {'event med':>10}"
        f" {'event max':>10}   (ms)"
    )
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, make in (("on the loop", opener(WriterOnLoop)), ("Recorder", opener(Recorder))):
            directory = Path(tmp) / name.replace(" ", "_")
            directory.mkdir()
            m = results[name] = asyncio.run(measure(make, directory, args.sessions, args.seconds))
            assert m["recorded"] == m["frames"], f"{name}: {m['frames'] - m['recorded']} lost"
            print(
                f"{name:>13} {m['per_frame_us']:>9.2f} {m['batch_p99_ms']:>10.3f} "
                f"{m['batch_max_ms']:>10.3f} {m['event_median_ms']:>10.3f} "
                f"{m['event_max_ms']:>10.3f}"
            )
    before, after = results["on the loop"], results["Recorder"]
    print(
        f"Recorder / on the loop: loop CPU per frame "
        f"{after['per_frame_us'] / before['per_frame_us']:.2f}, longest batch "
        f"{after['batch_max_ms'] / before['batch_max_ms']:.2f}; no frame lost"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
