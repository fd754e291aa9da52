"""Export speed: `sean-together export` of a simulated study against a plain full read of the same
MCAP files with the `mcap` reader, measured in the same run; and the export's window reads
through its own reading layer (storage/mcapfile.py) against the same windows read with the
`mcap` library's indexed reader.

The study is simulated first (a real server on 127.0.0.1, the simulator as SEAN and its
participants, several sessions at once), unless --data-dir points at an existing data folder.
Goals: export time <= 0.3 x full-read time, because the export seeks to the windows through the
MCAP index instead of reading every message; and the reading layer clearly faster than the
library on the same windows (<= 0.5 x), or it has no reason to exist.

Run: .venv/bin/python bench/export_speed.py [--sessions 10] [--concurrency 2] [--repeats 3]
     [--data-dir DIR] [--keep]
"""

from __future__ import annotations

import argparse
import asyncio
import secrets
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from clients.simulator.demo import run_simulated_session
from server.process import ServerProcess

GOAL = 0.3
LAYER_GOAL = 0.5


async def _one_session(server: ServerProcess, *, code: str, seed: int) -> str:
    sid, _ = await run_simulated_session(server, mode="vr", code=code, seed=seed)
    return sid


def simulate_study(
    data_dir: Path, *, sessions: int, concurrency: int, time_scale: float, first_seed: int = 1
) -> list[str]:
    """Run `sessions` simulated VR sessions (participant codes P01, P02, ...) into data_dir."""
    server = ServerProcess(data_dir, time_scale=time_scale, token=secrets.token_urlsafe(12))
    data_dir.mkdir(parents=True, exist_ok=True)
    server.start()
    try:

        async def run_all() -> list[str]:
            gate = asyncio.Semaphore(concurrency)

            async def gated(i: int) -> str:
                async with gate:
                    return await _one_session(server, code=f"P{i + 1:02d}", seed=first_seed + i)

            return await asyncio.gather(*(gated(i) for i in range(sessions)))

        return asyncio.run(run_all())
    finally:
        server.stop()


def full_read(paths: list[Path]) -> int:
    """Every message of every file, as a plain `mcap` reader gives them."""
    from mcap.reader import make_reader

    count = 0
    for path in paths:
        with open(path, "rb") as handle:
            for _ in make_reader(handle).iter_messages():
                count += 1
    return count


def windows_of(data_dir: Path) -> list[tuple[list[Path], float, list[tuple[int, int]]]]:
    """Per session: its recording parts, its time scale and each prompt's window (publish time
    range of the continuous streams), as the export computes them."""
    from storage.export import Exporter

    exporter = Exporter(data_dir, warn=lambda _msg: None)
    out = []
    for info in exporter.session_infos:
        prepared = exporter.prepare(info)
        if prepared is None:
            continue
        recording, _, timeline, _, _ = prepared
        recording.close()
        spans = [
            (s.lo_wall, s.hi_wall) for s in (exporter.steps_of(p, timeline) for p in info.prompts)
        ]
        out.append((exporter.recording_paths(info), info.time_scale, spans))
    return out


def read_windows_ours(sessions) -> int:
    """The windows through the export's reading layer: message headers with numpy, no
    payload touched."""
    from storage.export.recording import WINDOW_KINDS, Recording

    found = 0
    for paths, _, spans in sessions:
        recording = Recording(paths, lambda _msg: None, "bench")
        try:
            for lo, hi in spans:
                found += sum(len(m) for m in recording.window(WINDOW_KINDS, lo, hi).values())
        finally:
            recording.close()
    return found


def read_windows_library(sessions, lags: dict[Path, int]) -> int:
    """The same windows with the `mcap` library's indexed reader (it seeks to the chunks that
    overlap the log-time range): from half a second before each window to the largest delivery
    lag after it, measured beforehand, the tightest range it could be given."""
    from mcap.reader import make_reader

    from storage.export.recording import WINDOW_KINDS

    topics = [f"/world/{k}" for k in WINDOW_KINDS]
    found = 0
    for paths, _, spans in sessions:
        handles = [open(p, "rb") for p in paths]
        try:
            readers = [make_reader(h) for h in handles]
            for lo, hi in spans:
                for path, reader in zip(paths, readers):
                    for _, _, message in reader.iter_messages(
                        topics=topics,
                        starting_at=max(lo - 500_000_000, 0),
                        ending_at=hi + lags[path],
                        log_time_order=False,
                    ):
                        found += lo <= message.publish_time <= hi
        finally:
            for h in handles:
                h.close()
    return found


def delivery_lags(paths: list[Path]) -> dict[Path, int]:
    """The largest log minus publish time of a /world frame, per file (untimed)."""
    from mcap.reader import make_reader

    lags = {}
    for path in paths:
        with open(path, "rb") as handle:
            lags[path] = max(
                (
                    m.log_time - m.publish_time
                    for _, c, m in make_reader(handle).iter_messages()
                    if c.topic.startswith("/world/")
                ),
                default=0,
            )
    return lags


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=10)
    parser.add_argument("--concurrency", type=int, default=2)
    parser.add_argument("--time-scale", type=float, default=20.0)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each; medians shown")
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="an existing data folder to export instead of simulating one",
    )
    parser.add_argument("--keep", action="store_true", help="keep the simulated data folder")
    args = parser.parse_args(argv)

    from storage.export import ExportOptions, export_dataset

    tmp = Path(tempfile.mkdtemp(prefix="sean-export-bench-"))
    try:
        if args.data_dir is None:
            data_dir = tmp / "data"
            started = time.monotonic()
            simulate_study(
                data_dir,
                sessions=args.sessions,
                concurrency=args.concurrency,
                time_scale=args.time_scale,
            )
            print(
                f"simulated {args.sessions} sessions in {time.monotonic() - started:.0f} s "
                f"(clock x{args.time_scale:g}, {args.concurrency} at a time): {data_dir}"
            )
        else:
            data_dir = args.data_dir
        paths = sorted((data_dir / "recordings").glob("*.mcap"))
        size = sum(p.stat().st_size for p in paths)

        read_s, export_s = [], []
        messages = samples = 0
        for i in range(args.repeats):
            # Alternate the order so that neither always runs on a warmer cache.
            for which in ("read", "export") if i % 2 == 0 else ("export", "read"):
                started = time.perf_counter()
                if which == "read":
                    messages = full_read(paths)
                    read_s.append(time.perf_counter() - started)
                else:
                    report = export_dataset(
                        data_dir,
                        tmp / f"export{i}",
                        ExportOptions(),
                        progress=False,
                        warn=lambda _msg: None,
                    )
                    export_s.append(time.perf_counter() - started)
                    samples = report.samples
        sessions = windows_of(data_dir)
        lags = delivery_lags(paths)
        ours_s, library_s = [], []
        for i in range(args.repeats):
            for which in ("ours", "library") if i % 2 == 0 else ("library", "ours"):
                started = time.perf_counter()
                if which == "ours":
                    found_ours = read_windows_ours(sessions)
                    ours_s.append(time.perf_counter() - started)
                else:
                    found_library = read_windows_library(sessions, lags)
                    library_s.append(time.perf_counter() - started)
        if found_ours != found_library:
            print(
                f"the two readers disagree: {found_ours} window messages through the layer, "
                f"{found_library} through the library"
            )
            return 1
        read_med, export_med = statistics.median(read_s), statistics.median(export_s)
        ratio = export_med / read_med
        ours_med, library_med = statistics.median(ours_s), statistics.median(library_s)
        layer_ratio = ours_med / library_med
        print(
            f"{len(paths)} recordings, {size / 2**20:.1f} MiB, {messages} messages; "
            f"{samples} samples exported"
        )
        print(
            f"full read (mcap reader, every message): median {read_med:.3f} s "
            f"(runs: {', '.join(f'{t:.3f}' for t in read_s)})"
        )
        print(
            f"export (windows via the MCAP index):    median {export_med:.3f} s "
            f"(runs: {', '.join(f'{t:.3f}' for t in export_s)})"
        )
        print(f"ratio export / full read: {ratio:.3f} (goal <= {GOAL})")
        n_windows = sum(len(s[2]) for s in sessions)
        print(f"{n_windows} windows, {found_ours} window messages, read by both:")
        print(
            f"  mcap library, indexed reader:  median {library_med:.3f} s "
            f"(runs: {', '.join(f'{t:.3f}' for t in library_s)})"
        )
        print(
            f"  storage.mcapfile (the export): median {ours_med:.3f} s "
            f"(runs: {', '.join(f'{t:.3f}' for t in ours_s)})"
        )
        print(f"ratio reading layer / library: {layer_ratio:.3f} (goal <= {LAYER_GOAL})")
        return 0 if ratio <= GOAL and layer_ratio <= LAYER_GOAL else 1
    finally:
        if args.keep and args.data_dir is None:
            print(f"kept: {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
