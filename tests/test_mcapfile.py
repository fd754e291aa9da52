"""The MCAP reading layer (storage/mcapfile.py) against the `mcap` library's readers, on the same
files: whole, cut short at many byte offsets, and with a damaged chunk. The two must never
disagree about which messages a file holds."""

from __future__ import annotations

import io
import math
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Message as LibMessage
from mcap.stream_reader import StreamReader

from protocol.messages import StreamKind
from storage.mcapfile import McapFile, McapReadError, read_records
from storage.recorder import Recorder
from storage.recovery import recover

NS = 1_000_000_000
T0 = 1_800_000_000 * NS


def write_recording(path: Path, *, frames: int = 600) -> Path:
    """A session-shaped recording: three streams, protocol effects and notes, small chunks (as
    the live recorder's frequent flushes make them), so that a cut lands in every kind of
    record."""
    with Recorder(
        path, metadata={"session_id": "se_read", "mode": "vr"}, chunk_size=4 * 1024
    ) as rec:
        rec.add_stream("robot_pose", StreamKind.ROBOT_POSE)
        rec.add_stream("gaze", StreamKind.GAZE)
        rec.add_stream("goal", StreamKind.GOAL)
        rec.write(
            "/protocol/effects",
            log_time=T0,
            message={"kind": "task_started", "due": T0, "active": 0},
        )
        rec.write_frame("goal", seq=0, log_time=T0, publish_time=T0, data={"x": 5.0, "y": 1.0})
        for k in range(frames):
            t = T0 + k * NS // 60
            rec.write_frame(
                "robot_pose",
                seq=k,
                log_time=t + 15_000_000,
                publish_time=t,
                data={"x": k / 60, "y": math.sin(k / 30), "yaw": 0.1 * k},
            )
            if k % 2 == 0:
                rec.write_frame(
                    "gaze",
                    seq=k // 2,
                    log_time=t + 9_000_000,
                    publish_time=t,
                    data={"yaw": 0.01 * k, "pitch": 0.0, "valid": k % 7 != 0},
                )
            if k % 150 == 149:
                rec.write(
                    "/session/notes",
                    log_time=t,
                    message={"text": f"note {k}", "kind": "experimenter"},
                )
                rec.flush()
    return path


def key(topic: str, message) -> tuple:
    return (topic, message.sequence, message.log_time, message.publish_time, bytes(message.data))


def library_stream(data: bytes) -> tuple[list[tuple], bool]:
    """Messages in file order as the library's stream reader gives them, up to where it stops;
    and whether it read the whole file without an error."""
    channels, out = {}, []
    try:
        for record in StreamReader(io.BytesIO(data), validate_crcs=True).records:
            if isinstance(record, LibMessage):
                out.append(key(channels[record.channel_id], record))
            elif hasattr(record, "topic") and hasattr(record, "message_encoding"):
                channels[record.id] = record.topic
    except Exception:  # noqa: BLE001 - any error ends the library's read: that is the point
        return out, False
    return out, True


def ours_linear(path: Path) -> tuple[list[tuple], object]:
    scan, messages = read_records(path)
    return [key(channel.topic, message) for channel, message in messages], scan


def ours_random(path: Path) -> tuple[list[tuple], McapFile | None]:
    try:
        with McapFile(path) as f:
            return [key(f.channels[m.channel_id].topic, m) for m in f.messages()], f
    except McapReadError:
        return [], None


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    return write_recording(tmp_path_factory.mktemp("mcapfile") / "se_read.mcap")


def test_a_whole_file_reads_the_same_as_with_the_mcap_library(recording):
    data = recording.read_bytes()
    with open(recording, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        library = [
            key(channel.topic, message)
            for _, channel, message in reader.iter_messages(log_time_order=False)
        ]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    assert len(library) > 900 and len(summary.chunk_indexes) > 10

    linear, scan = ours_linear(recording)
    assert linear == library_stream(data)[0] == library  # file order, message for message
    assert scan.complete and scan.damage is None and scan.messages == len(library)
    assert [(m.name, m.metadata) for m in scan.metadata] == metadata
    assert (scan.profile, scan.library) == ("sean-together", "sean-together/1")

    random, f = ours_random(recording)
    assert f.indexed and len(f.chunks) == len(summary.chunk_indexes)
    assert Counter(random) == Counter(library)
    assert {c.id: (c.topic, c.schema_id, c.message_encoding) for c in f.channels.values()} == {
        c.id: (c.topic, c.schema_id, c.message_encoding) for c in summary.channels.values()
    }
    assert {s.id: (s.name, s.encoding, s.data) for s in f.schemas.values()} == {
        s.id: (s.name, s.encoding, bytes(s.data)) for s in summary.schemas.values()
    }


def _cuts(recording: Path) -> list[int]:
    """Byte offsets to cut at: around the start and end of every chunk and its message indexes,
    inside the summary, and evenly spread over the rest."""
    size = recording.stat().st_size
    with open(recording, "rb") as handle:
        summary = make_reader(handle).get_summary()
    edges = set()
    for ci in summary.chunk_indexes:
        end = ci.chunk_start_offset + ci.chunk_length
        for at in (ci.chunk_start_offset, end, end + ci.message_index_length):
            edges.update((at - 1, at, at + 1, at + 9))
    edges.update(range(0, 40, 3))  # the magic and the header
    edges.update(range(0, size, max(1, size // 41)))
    edges.update(range(size - 40, size, 3))  # the footer and the closing magic
    return sorted(e for e in edges if 0 <= e < size)


def test_a_file_cut_short_anywhere_reads_the_same_as_with_the_mcap_library(recording, tmp_path):
    data = recording.read_bytes()
    everything = library_stream(data)[0]
    cut_path = tmp_path / "cut.mcap"
    cuts = _cuts(recording)
    assert len(cuts) > 100
    for at in cuts:
        cut_path.write_bytes(data[:at])
        library, whole = library_stream(data[:at])
        assert not whole, at
        linear, scan = ours_linear(cut_path)
        assert linear == library, at
        assert not scan.complete and scan.damage, at
        random, f = ours_random(cut_path)
        assert Counter(random) == Counter(library), at
        if f is not None:
            assert not f.indexed and f.summary_error, at
        # A cut-short file holds a prefix of the whole file's messages.
        assert library == everything[: len(library)], at


def test_a_damaged_chunk_costs_its_own_messages_and_the_read_goes_on(recording, tmp_path):
    data = bytearray(recording.read_bytes())
    with open(recording, "rb") as handle:
        reader = make_reader(handle)
        chunks = sorted(reader.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[len(chunks) // 2]
    data[victim.chunk_start_offset + victim.chunk_length - 5] ^= 0xFF  # in the compressed data
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))

    library, whole = library_stream(bytes(data))
    assert not whole  # the library's stream reader stops at the bad chunk
    linear, scan = ours_linear(damaged)
    assert linear[: len(library)] == library and len(linear) > len(library)
    assert scan.complete and f"chunk at byte {victim.chunk_start_offset} unreadable" in scan.damage
    everything = library_stream(recording.read_bytes())[0]
    lost = Counter(everything) - Counter(linear)
    assert not Counter(linear) - Counter(everything)  # nothing invented
    # What is lost is exactly the victim's messages: all within its log-time range.
    assert lost and all(
        victim.message_start_time <= k[2] <= victim.message_end_time for k in lost.elements()
    )


def test_recovery_rewrites_what_a_cut_short_file_holds_as_a_complete_file(recording, tmp_path):
    data = recording.read_bytes()
    path = tmp_path / "se_cut.mcap"
    path.write_bytes(data[: int(len(data) * 0.7)])
    library, _ = library_stream(path.read_bytes())
    done = recover(path)
    assert (
        done.messages == len(library) and done.damaged.read_bytes() == data[: int(len(data) * 0.7)]
    )
    assert "cut short" in done.damage
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        again = [
            key(channel.topic, message)
            for _, channel, message in reader.iter_messages(log_time_order=False)
        ]
        assert [m.name for m in reader.iter_metadata()] == ["session"]
    assert again == library
