"""The recorder: valid MCAP for both readers, and `flush()` means in the file when it returns.

The recorder writes from a writer thread, so these tests read the file the way a crash
would leave it: a copy of its bytes taken while the recorder is still open.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import random
import shutil
import threading
import time
import tracemalloc
from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

import storage.recorder
from protocol.messages import StreamKind
from storage.recorder import Recorder, RecorderError
from tests.mcap_node import assert_node_reads_it_all
from tests.timeouts import timeout

T0 = 1_760_000_000_000_000_000
MS = 1_000_000
FACE = {"values": [round(0.01 * i, 3) for i in range(73)]}


def pose(i: int) -> dict:
    return {"x": 0.1 * i, "y": 2.0, "yaw": 0.01 * i}


def messages_in_copy(path: Path, tmp: Path) -> list[tuple[str, Message]]:
    """(topic, message) as a crash right now would leave them: the file's bytes so far, read in
    order until they end (no footer, perhaps a record cut short)."""
    copy = tmp / f"copy-{time.monotonic_ns()}.mcap"
    shutil.copyfile(path, copy)
    topics: dict[int, str] = {}
    found = []
    with open(copy, "rb") as handle:
        try:
            for record in StreamReader(handle, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    found.append((topics[record.channel_id], record))
        except (EndOfFile, EOFError):
            pass
    return found


def test_a_recording_reads_back_whole_in_python_and_in_mcap_core(tmp_path):
    path = tmp_path / "se_x.mcap"
    written: dict[str, list[tuple[int, int, dict]]] = {}  # topic -> (seq, publish_time, data)
    # Small chunks and flushes of every kind in between, as a live session makes them.
    with Recorder(path, metadata={"session_id": "se_x", "seed": 7}, chunk_size=4096) as rec:
        for name, kind in (
            ("robot_pose", StreamKind.ROBOT_POSE),
            ("face", StreamKind.FACE),
            ("pedestrians", StreamKind.PEDESTRIANS),
        ):
            rec.add_stream(name, kind)
        for i in range(600):
            t = T0 + i * 17 * MS
            frames = {
                "robot_pose": pose(i),
                "face": FACE,
                "pedestrians": {"agents": [{"id": "p1", **pose(i)}]},
            }
            for name, data in frames.items():
                rec.write_frame(name, seq=i, log_time=t + 3 * MS, publish_time=t, data=data)
                written.setdefault(f"/world/{name}", []).append((i, t, data))
            if i % 97 == 0:
                rec.write("/protocol/events", log_time=t, message={"kind": "tick", "at": t})
                rec.write_log(f"event {i}", log_time=t)
                rec.flush()
            elif i % 31 == 0:
                rec.maybe_flush()
        rec.add_stream("occupancy", StreamKind.OCCUPANCY)
        rec.write_frame(
            "occupancy",
            seq=0,
            log_time=T0,
            publish_time=T0,
            data={
                "resolution": 0.5,
                "width": 2,
                "height": 1,
                "origin": {"x": 0, "y": 0},
                "data": [0, -1],
            },
        )
        rec.write_clock("world", log_time=T0, message={"offset": 5, "rtt": 10})

    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert [m.name for m in reader.iter_metadata()] == ["session"]
        by_topic: dict[str, list[tuple[int, int, dict]]] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append(
                (message.sequence, message.publish_time, json.loads(message.data))
            )
    for topic, expected in written.items():
        assert by_topic[topic] == expected, topic
    assert len(summary.chunk_indexes) > 10
    assert summary.statistics.message_count == sum(map(len, by_topic.values()))
    assert len(by_topic["/foxglove/occupancy"]) == 1 and len(by_topic["/clock/world"]) == 1
    # Foxglove copies of the poses at most every 33 ms of capture time: every other one here.
    assert len(by_topic["/foxglove/tf"]) == 300
    assert_node_reads_it_all(path)


def test_flush_puts_everything_so_far_in_the_file_before_it_returns(tmp_path):
    path = tmp_path / "se_f.mcap"
    with Recorder(path, metadata={}, flush_interval_s=3600) as rec:
        rec.add_stream("robot_pose", StreamKind.ROBOT_POSE)
        for round_ in range(5):
            for i in range(50):
                t = T0 + (round_ * 50 + i) * MS
                rec.write_frame(
                    "robot_pose", seq=round_ * 50 + i, log_time=t, publish_time=t, data=pose(i)
                )
            rec.write("/protocol/answers", log_time=t, message={"prompt_id": f"p{round_}"})
            rec.flush()
            on_disk = messages_in_copy(path, tmp_path)
            answers = [
                json.loads(m.data)["prompt_id"]
                for topic, m in on_disk
                if topic == "/protocol/answers"
            ]
            assert answers == [f"p{r}" for r in range(round_ + 1)]
            assert sum(topic == "/world/robot_pose" for topic, _ in on_disk) == 50 * (round_ + 1)


async def test_flush_nowait_is_awaitable_and_done_once_in_the_file(tmp_path):
    path = tmp_path / "se_a.mcap"
    with Recorder(path, metadata={}) as rec:
        rec.write("/protocol/events", log_time=T0, message={"kind": "start"})
        await asyncio.wait_for(asyncio.wrap_future(rec.flush_nowait()), timeout(5))
        assert [(topic, json.loads(m.data)) for topic, m in messages_in_copy(path, tmp_path)] == [
            ("/protocol/events", {"kind": "start"})
        ]


def test_maybe_flush_hands_the_chunk_over_and_the_thread_writes_it(tmp_path):
    path = tmp_path / "se_m.mcap"
    with Recorder(path, metadata={}, flush_interval_s=0.0) as rec:
        rec.add_stream("face", StreamKind.FACE)
        assert not rec.maybe_flush()  # nothing to write
        rec.write_frame("face", seq=0, log_time=T0, publish_time=T0, data=FACE)
        assert rec.maybe_flush()
        deadline = time.monotonic() + timeout(5)
        while not messages_in_copy(path, tmp_path):
            assert time.monotonic() < deadline, "the handed-over chunk never reached the file"
            time.sleep(0.01)
        assert len(rec.flush_latencies) == 1 and rec.flush_latencies[0] > 0


def test_a_disk_error_is_raised_by_the_next_flush_and_by_close(tmp_path):
    rec = Recorder(Path("/dev/full"), metadata={})  # every write fails: no space left
    rec.write("/protocol/events", log_time=T0, message={"kind": "start"})
    with pytest.raises(RecorderError, match="failed") as failed:
        rec.flush()
    assert isinstance(failed.value.__cause__, OSError)
    rec.write("/protocol/events", log_time=T0, message={"kind": "more"})  # does not hang
    with pytest.raises(RecorderError):
        rec.close()
    rec.flush()  # closed: nothing more to write, nothing raised twice


def test_close_waits_for_the_file_and_what_comes_after_is_dropped(tmp_path):
    path = tmp_path / "se_c.mcap"
    rec = Recorder(path, metadata={})
    rec.add_stream("gaze", StreamKind.GAZE)
    rec.write_frame("gaze", seq=0, log_time=T0, publish_time=T0, data={"yaw": 0.1})
    rec.close()
    assert path.read_bytes().endswith(b"\x89MCAP0\r\n")  # the footer's magic: complete
    rec.write_frame("gaze", seq=1, log_time=T0, publish_time=T0, data={"yaw": 0.2})
    rec.write_clock("phone", log_time=T0, message={"offset": 1})
    rec.flush()
    rec.close()
    with open(path, "rb") as handle:
        assert [m.sequence for _, _, m in make_reader(handle).iter_messages()] == [0]


def test_recorders_sharing_the_writer_thread_each_get_their_own_messages_in_order(tmp_path):
    paths = [tmp_path / f"se_{i}.mcap" for i in range(3)]
    recorders = [Recorder(p, metadata={}, flush_interval_s=0.0) for p in paths]
    for rec in recorders:
        rec.add_stream("robot_pose", StreamKind.ROBOT_POSE)
    for i in range(300):
        for n, rec in enumerate(recorders):
            rec.write_frame("robot_pose", seq=i, log_time=T0 + i, publish_time=T0 + i, data=pose(n))
            if i % 7 == n:
                rec.maybe_flush()  # handed over, written by the thread while others write
        if i % 50 == 0:
            recorders[i % 3].flush()
    for rec in recorders:
        rec.close()
    for n, path in enumerate(paths):
        with open(path, "rb") as handle:
            found = [
                (m.sequence, json.loads(m.data)["x"])
                for _, channel, m in make_reader(handle).iter_messages(log_time_order=False)
                if channel.topic == "/world/robot_pose"
            ]
        assert found == [(i, pose(n)["x"]) for i in range(300)]


def test_a_disk_that_cannot_keep_up_makes_the_writer_wait_instead_of_filling_memory(
    tmp_path, monkeypatch
):
    limit, chunk = 64 * 1024, 16 * 1024
    monkeypatch.setattr(storage.recorder, "MAX_PENDING_BYTES", limit)
    pipe = tmp_path / "slow.mcap"
    os.mkfifo(pipe)  # a "disk" that takes nothing until it is read
    received, go = bytearray(), threading.Event()

    def disk():
        with open(pipe, "rb") as handle:
            go.wait()
            while block := handle.read(65536):
                received.extend(block)

    reader = threading.Thread(target=disk)
    reader.start()
    rec = Recorder(pipe, metadata={}, chunk_size=chunk)
    rec.add_stream("face", StreamKind.FACE)
    written, peak = [0], [0]

    noise = random.Random(5)  # frames that do not compress away: the pipe fills up
    frames = [{"values": [noise.random() for _ in range(73)]} for _ in range(2000)]

    def produce():
        for i, data in enumerate(frames):  # about 3 MB of records
            rec.write_frame("face", seq=i, log_time=T0 + i, publish_time=T0 + i, data=data)
            peak[0] = max(peak[0], rec._writer._pending)
            written[0] = i + 1
        rec.close()

    producer = threading.Thread(target=produce)
    producer.start()
    deadline, last = time.monotonic() + timeout(10), -1
    while written[0] == 0 or written[0] != last:  # until the producer stops making progress
        assert time.monotonic() < deadline and producer.is_alive(), "never held back"
        last = written[0]
        time.sleep(0.3)
    assert 0 < written[0] < 2000 and peak[0] <= limit + 2 * chunk
    go.set()
    producer.join(timeout(20))
    reader.join(timeout(20))
    assert not producer.is_alive() and peak[0] <= limit + 2 * chunk
    found = [m.sequence for _, _, m in make_reader(io.BytesIO(bytes(received))).iter_messages()]
    assert found == list(range(2000))


def test_a_long_recording_keeps_its_chunk_indexes_on_disk_not_in_memory(tmp_path, monkeypatch):
    """A chunk index is about 150 bytes, 4 a second per session: an hour-long session would hold
    2 MB of them until its file closes. They wait in a file; the summary copies them in pieces
    (made small here, so that the copy takes many)."""
    monkeypatch.setattr(storage.recorder, "_SUMMARY_PIECE", 4096)
    path = tmp_path / "se_long.mcap"
    note = {"text": "n", "kind": "note"}
    used = []
    tracemalloc.start()
    try:
        with Recorder(path, metadata={}, chunk_size=1) as rec:  # a chunk per message
            for i in range(9000):
                rec.write("/session/notes", log_time=T0 + i * MS, message=note)
                if i in (999, 8999):
                    rec.flush()
                    used.append(tracemalloc.get_traced_memory()[0])
    finally:
        tracemalloc.stop()
    # 8000 chunk indexes held in memory were 1.3 MB; the flush waits (4096 ints) and the free
    # lists of a few small types are about 0.3 MB.
    assert used[1] - used[0] < 600_000, used
    assert not [p for p in tmp_path.iterdir() if p != path]  # the index file has no name
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        assert summary is not None and len(summary.chunk_indexes) >= 9000
        assert summary.statistics is not None and summary.statistics.message_count == 9000
    # Both readers find every message through the summary's chunk indexes.
    assert assert_node_reads_it_all(path)["indexed"]["channels"]["/session/notes"]["count"] == 9000
