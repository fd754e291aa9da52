"""What a recording holds in memory as it gets longer: the server's RSS per session-hour.

One session's frames at the VR rate (bench/recorder_loop.py's: 6 frames per 60 Hz tick), on
simulated time as fast as the machine goes, the open chunk handed to the writer thread every
0.25 s of session time as the runner does (and written at once: the writer thread is not
raced), for --minutes of session time. Two ways, each in a
process of its own (so that neither reuses memory the other freed):

  in memory  the summary's chunk indexes kept in the process until the file closes, as the
             recorder did before (here: in an in-memory file, the most compact way to keep them)
  on disk    storage.recorder: they wait in an unnamed file next to the recording

Prints RSS and Python's allocated blocks after one minute of session time and at the end, the
growth per session-hour, the chunk indexes' size in the summary, and the ratio. The files are
checked afterwards (message count, chunk count). A busy machine changes the run time, not the
figures.

Run: .venv/bin/python bench/recorder_memory.py [--minutes 60]
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from mcap.reader import make_reader

from clients.simulator.load import STREAMS, TICK_NS, tick_frames
from protocol.messages import StreamKind
from storage.recorder import Recorder

T0 = 1_800_000_000_000_000_000
TICKS_PER_S = 60
HAND_OFF_TICKS = 15  # 0.25 s of session time: the runner's maybe_flush cadence


class IndexesInMemory(Recorder):
    """The recorder with its chunk indexes kept in the process until the file closes."""

    def __init__(self, path: Path, **kwargs):
        super().__init__(path, **kwargs)
        self._writer._chunk_indexes.close()  # before any chunk: nothing written to it yet
        self._writer._chunk_indexes = io.BytesIO()


def rss_mib() -> float:
    with open("/proc/self/status") as status:
        kib = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))
    return kib / 1024


def record(variant: str, minutes: float, folder: Path) -> dict:
    kind = IndexesInMemory if variant == "in memory" else Recorder
    path = folder / "session.mcap"
    recorder = kind(path, metadata={"bench": "recorder_memory"})
    for name, stream_kind in STREAMS:
        recorder.add_stream(name, StreamKind(stream_kind))
    seqs = {name: 0 for name, _ in STREAMS}
    ticks = round(minutes * 60 * TICKS_PER_S)
    figures: dict = {"variant": variant}
    t = T0
    for tick in range(1, ticks + 1):
        for frame in tick_frames(seqs, t):
            recorder.write_frame(
                frame["stream"],
                seq=frame["seq"],
                log_time=t + 2_000_000,
                publish_time=frame["t"],
                data=frame["data"],
            )
        t += TICK_NS
        if tick % HAND_OFF_TICKS == 0:
            # What maybe_flush hands over, written before going on: faster than real time, the
            # chunks would otherwise pile up for the writer thread (up to MAX_PENDING_BYTES).
            recorder.flush()
        if tick == 60 * TICKS_PER_S:
            recorder.flush()
            figures["warm"] = (rss_mib(), sys.getallocatedblocks())
    recorder.flush()
    figures["end"] = (rss_mib(), sys.getallocatedblocks())
    figures["index_bytes"] = recorder._writer._chunk_indexes.tell()
    recorder.close()
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and summary.statistics is not None
    figures["messages"] = summary.statistics.message_count
    figures["chunks"] = len(summary.chunk_indexes)
    figures["file_bytes"] = path.stat().st_size
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="session time to record")
    parser.add_argument("--variant", choices=["in memory", "on disk"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.minutes <= 1:
        parser.error("--minutes must be more than 1 (the first minute is the warm-up)")
    if args.variant:
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(record(args.variant, args.minutes, Path(tmp))))
        return 0
    results = []
    for variant in ("in memory", "on disk"):
        run = subprocess.run(
            [sys.executable, __file__, "--minutes", str(args.minutes), "--variant", variant],
            capture_output=True,
            text=True,
            check=True,
        )
        results.append(json.loads(run.stdout))
    hours = (args.minutes - 1) / 60
    print(f"one VR session, {args.minutes:g} min of session time, a chunk every 0.25 s")
    growth = {}
    for r in results:
        (rss0, blocks0), (rss1, blocks1) = r["warm"], r["end"]
        growth[r["variant"]] = (rss1 - rss0) / hours
        print(
            f"  {r['variant']:9}  RSS {rss0:6.1f} MiB after 1 min, {rss1:6.1f} MiB at the end: "
            f"{growth[r['variant']]:+6.2f} MiB per session-hour; Python blocks "
            f"{(blocks1 - blocks0) / hours:+9.0f} per hour; {r['messages']} messages, "
            f"{r['chunks']} chunks, {r['file_bytes'] / 2**20:.0f} MiB file"
        )
    index_mib = results[1]["index_bytes"] / 2**20
    print(
        f"  chunk indexes in the summary: {index_mib:.2f} MiB "
        f"({results[1]['index_bytes'] / results[1]['chunks']:.0f} bytes a chunk)"
    )
    if growth["on disk"] > 0:
        print(f"  growth in memory / on disk: {growth['in memory'] / growth['on disk']:.1f}x")
    else:
        print(f"  growth on disk: none ({growth['on disk']:+.2f} MiB per hour)")
    ok = results[0]["messages"] == results[1]["messages"] and results[0]["chunks"] > 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
