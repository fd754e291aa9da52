"""`sean-together demo`: a complete simulated VR study session, end to end, on a real server.

Starts `sean-together serve` (SQLite and MCAP files in the data folder), creates a session for the
default study, runs the simulator as SEAN and its participant through every task, and reports
where the results are.

The demo is the simulator's driver, not a wire client: it composes a server (a child process,
`server.process`: nothing of the server runs here), the simulator, and for `--predict` the export
and the model from `storage` (docs/architecture.md, "The tool belt").
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import sys
import time
from pathlib import Path

from clients.simulator.client import SimulatorError, run_simulation
from server.process import ServerProcess


async def run_simulated_session(
    server: ServerProcess, *, mode: str, code: str, seed: int, on_created=None
):
    """Create a session on `server`, run the simulator in it as SEAN and its participant, start
    it once the world is connected (as an experimenter would), and wait for the end.
    Returns (session id, SimulationResult); `on_created(session, credentials)` is called first."""
    session = await asyncio.to_thread(
        server.api, "POST", "/api/sessions", {"mode": mode, "participant_code": code, "seed": seed}
    )
    sid = session["id"]
    creds = await asyncio.to_thread(server.api, "GET", f"/api/sessions/{sid}/credentials")
    if on_created:
        on_created(session, creds)
    simulation = asyncio.create_task(
        run_simulation(
            server.ws_url,
            world_token=creds["world_token"],
            phone_token=creds["phone_token"],
            mode=mode,
            seed=seed,
        )
    )
    deadline = time.monotonic() + 30
    while not any(
        e["kind"] == "client_connected"
        for e in await asyncio.to_thread(server.api, "GET", f"/api/sessions/{sid}/events")
    ):
        if simulation.done() or time.monotonic() > deadline:
            break
        await asyncio.sleep(0.05)
    await asyncio.to_thread(server.api, "POST", f"/api/sessions/{sid}/start")
    return sid, await simulation


def train_on_earlier_sessions(data_dir: Path, mode: str) -> Path | None:
    """`demo --predict`: export the folder's ended sessions and train the live model on them
    (docs/prediction.md); None, said why, when there are fewer than three."""
    from storage.dataset import load_dataset
    from storage.export import export_dataset
    from storage.layout import DatabaseNotFound, DataLayout
    from storage.model import train

    try:  # the server the demo starts keeps SQLite in the data folder (no database URL)
        db = DataLayout(data_dir).open_database(create=False)
    except DatabaseNotFound:
        ended = []
    else:
        ended = [r.id for r in db.list_sessions() if r.status == "ended"]
        db.close()
    if len(ended) < 3:
        print(
            f"error: demo --predict trains on the folder's earlier sessions and needs at least "
            f"three; {data_dir} has {len(ended)}: run `sean-together demo --data-dir "
            f"{data_dir}` {3 - len(ended)} more time(s) first",
            file=sys.stderr,
        )
        return None
    out = data_dir / "exports" / "demo-predict"
    print(f"training the live model on {len(ended)} earlier sessions ...", flush=True)
    export_dataset(data_dir, out, sessions=ended, progress=False, force=True, warn=lambda _m: None)
    model = train(load_dataset(out), feature_set="nav+facial" if mode == "vr" else "nav")
    path = model.save(data_dir / "models" / "demo.skops")
    print(f"model:    {path} ({model.feature_set}, {model.trained_on['samples']} samples)")
    return path


def report_predictions(prompts: list[dict]) -> None:
    """How the live model did: per question, the answers it predicted exactly."""
    answered = [p for p in prompts if p["outcome"] == "answered" and p.get("prediction")]
    if not answered:
        print("predicted: no answered prompt has a live prediction")
        return
    parts = []
    for question in answered[0]["prediction"]:
        hits = sum(
            a["rating"] == p["prediction"][question]["rating"]
            for p in answered
            for a in p["answers"]
            if a["question_id"] == question
        )
        parts.append(f"{question} {hits}/{len(answered)}")
    print(
        f"predicted at the prompts' openings, exactly right: {', '.join(parts)} (GET "
        f"/api/sessions/<id>/prompts; /prediction/* in the recording)"
    )


def run_demo(
    *,
    data_dir: Path,
    time_scale: float,
    mode: str,
    seed: int | None,
    keep_serving: bool,
    port: int | None = None,
    predict: bool = False,
) -> int:
    from storage.layout import DataLayout  # here, so that building the CLI parser stays quick

    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    token = os.environ.get("SEAN_TOGETHER_EXPERIMENTER_TOKEN") or secrets.token_urlsafe(18)
    env = {}
    if predict:
        model = train_on_earlier_sessions(data_dir, mode)
        if model is None:
            return 2
        env["SEAN_TOGETHER_MODEL"] = str(model)
    server = ServerProcess(data_dir, time_scale=time_scale, token=token, port=port, extra_env=env)
    started = time.monotonic()
    server.start()
    try:

        def announce(session, _creds):
            print(f"console:  {server.base_url}/console/#session/{session['id']}")
            print(f"          (experimenter token: {token})")
            print(
                f"session:  {session['id']} ({mode}, seed {seed}, clock x{time_scale:g}); "
                f"server log {server.log_path}",
                flush=True,
            )

        # Each demo run into the same folder is a new simulated participant, so that a few runs
        # make a dataset that `sean-together baseline` can split by participant.
        number = len(server.api("GET", "/api/sessions")) + 1
        seed = number if seed is None else seed
        try:
            sid, result = asyncio.run(
                run_simulated_session(
                    server, mode=mode, code=f"DEMO-{number:02d}", seed=seed, on_created=announce
                )
            )
        except SimulatorError as exc:
            print(f"error: the simulator failed: {exc}", file=sys.stderr)
            return 1
        final = server.api("GET", f"/api/sessions/{sid}")
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        answered = sum(p["outcome"] == "answered" for p in prompts)
        frames = sum(result.frames_sent.values())
        print(
            f"done in {time.monotonic() - started:.1f} s: session {final['status']} "
            f"({final['ended_reason']}); {result.tasks_finished} tasks, goals reached "
            f"{result.goals_reached}; {answered}/{len(prompts)} prompts answered; "
            f"{frames} frames sent, {result.errors_received} errors"
        )
        print(f"database: {DataLayout(data_dir).database_file}")
        print(f"recording: {final['recording']}")
        if predict:
            report_predictions(prompts)
        if final["status"] != "ended" or result.errors_received:
            return 1
        if keep_serving:
            print(f"serving at {server.base_url} until interrupted (Ctrl-C)", flush=True)
            try:
                server.proc.wait()
            except KeyboardInterrupt:
                pass
        return 0
    finally:
        server.stop()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data-dir", type=Path, default=Path("data/demo"))
    parser.add_argument(
        "--time-scale",
        type=float,
        default=20.0,
        help="clock speed of the demo server and simulator (default 20)",
    )
    parser.add_argument("--mode", choices=("vr", "real"), default="vr")
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="default: the number of this run in the data folder (1, 2, ...)",
    )
    parser.add_argument("--port", type=int, default=None, help="default: a free port")
    parser.add_argument(
        "--keep-serving",
        action="store_true",
        help="keep the server up after the session, to look at it in the console",
    )
    parser.add_argument(
        "--predict",
        action="store_true",
        help="train the live model on the folder's earlier sessions (at least "
        "three) and predict this one live (docs/prediction.md)",
    )


def cli(args: argparse.Namespace) -> int:
    return run_demo(
        data_dir=args.data_dir,
        time_scale=args.time_scale,
        mode=args.mode,
        seed=args.seed,
        keep_serving=args.keep_serving,
        port=args.port,
        predict=args.predict,
    )
