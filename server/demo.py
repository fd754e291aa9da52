"""`sean-together demo`: a complete simulated VR study session, end to end, on a real server.

Starts `sean-together serve` (SQLite and MCAP files in the data folder), creates a session for the
default study, runs the simulator as SEAN and its participant through every task, and reports
where the results are.
"""

from __future__ import annotations

import asyncio
import os
import secrets
import sys
import time
from pathlib import Path

from server.launcher import ServerProcess


def run_demo(*, data_dir: Path, time_scale: float, mode: str, seed: int, keep_serving: bool,
             port: int | None = None) -> int:
    from clients.simulator.client import SimulatorError, run_simulation

    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    token = os.environ.get("SEAN_TOGETHER_EXPERIMENTER_TOKEN") or secrets.token_urlsafe(18)
    server = ServerProcess(data_dir, time_scale=time_scale, token=token, log_level="warning")
    if port:
        server.port = port
        server.base_url = f"http://127.0.0.1:{port}"
        server.ws_url = f"ws://127.0.0.1:{port}/ws"
    started = time.monotonic()
    server.start()
    try:
        session = server.api("POST", "/api/sessions", {"mode": mode, "participant_code": "DEMO",
                                                       "seed": seed})
        sid = session["id"]
        creds = server.api("GET", f"/api/sessions/{sid}/credentials")
        print(f"console:  {server.base_url}/console/#session/{sid}")
        print(f"          (experimenter token: {token})")
        print(f"session:  {sid} ({mode}, seed {seed}, clock x{time_scale:g}); server log "
              f"{server.log_path}", flush=True)

        async def session_run():
            simulation = asyncio.create_task(run_simulation(
                server.ws_url, world_token=creds["world_token"], phone_token=creds["phone_token"],
                mode=mode, seed=seed))
            # Start once the world is connected, as an experimenter would.
            deadline = time.monotonic() + 30
            while not any(e["kind"] == "client_connected" for e in await asyncio.to_thread(
                    server.api, "GET", f"/api/sessions/{sid}/events")):
                if simulation.done() or time.monotonic() > deadline:
                    break
                await asyncio.sleep(0.05)
            await asyncio.to_thread(server.api, "POST", f"/api/sessions/{sid}/start")
            return await simulation

        try:
            result = asyncio.run(session_run())
        except SimulatorError as exc:
            print(f"error: the simulator failed: {exc}", file=sys.stderr)
            return 1
        final = server.api("GET", f"/api/sessions/{sid}")
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        answered = sum(p["outcome"] == "answered" for p in prompts)
        frames = sum(result.frames_sent.values())
        print(f"done in {time.monotonic() - started:.1f} s: session {final['status']} "
              f"({final['ended_reason']}); {result.tasks_finished} tasks, goals reached "
              f"{result.goals_reached}; {answered}/{len(prompts)} prompts answered; "
              f"{frames} frames sent, {result.errors_received} errors")
        print(f"database: {data_dir / 'sean-together.db'}")
        print(f"recording: {final['recording']}")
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
