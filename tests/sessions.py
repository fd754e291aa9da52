"""Short simulated sessions on a live server, for the export's tests: a one-task study and one
session run by the simulator as SEAN (and, in real mode, its phone)."""

from __future__ import annotations

import asyncio
import time

from tests.studies import default_study_data, study_toml
from tests.timeouts import timeout


def one_task_study() -> str:
    """The paper's protocol cut to its first task of at most 72 s: four prompts."""
    return study_toml({"tasks": default_study_data()["tasks"][:1], "tasks.*.max_duration_s": 72.0})


async def run_session(
    server,
    study_id: str,
    *,
    mode: str = "vr",
    seed: int = 5,
    code: str = "P01",
    sim_seed: int | None = None,
    seconds: float = 120,
    **create,
) -> str:
    """One session of `study_id` (more of POST /api/sessions' body in `create`), started once
    the world is connected; its id when it ended. The simulator runs with `sim_seed` (default:
    the session's seed) and must finish within `seconds` (times the test timeout scale)."""
    from clients.simulator.client import run_simulation

    session = await asyncio.to_thread(
        server.api,
        "POST",
        "/api/sessions",
        {"mode": mode, "study_id": study_id, "participant_code": code, "seed": seed, **create},
    )
    sid = session["id"]
    deadline = time.monotonic() + timeout(60)
    while create.get("model") and not session["model"]["ready"]:  # the process reads it first
        assert session["model"]["status"] == "predicting" and time.monotonic() < deadline, session
        await asyncio.sleep(0.05)
        session = await asyncio.to_thread(server.api, "GET", f"/api/sessions/{sid}")
    creds = await asyncio.to_thread(server.api, "GET", f"/api/sessions/{sid}/credentials")
    simulation = asyncio.create_task(
        run_simulation(
            server.ws_url,
            world_token=creds["world_token"],
            phone_token=creds["phone_token"],
            mode=mode,
            seed=seed if sim_seed is None else sim_seed,
        )
    )
    deadline = time.monotonic() + timeout(30)
    while not any(
        e["kind"] == "client_connected"
        for e in await asyncio.to_thread(server.api, "GET", f"/api/sessions/{sid}/events")
    ):
        assert not simulation.done() and time.monotonic() < deadline
        await asyncio.sleep(0.05)
    await asyncio.to_thread(server.api, "POST", f"/api/sessions/{sid}/start")
    result = await asyncio.wait_for(simulation, timeout(seconds))
    assert result.session_ended == "completed", result
    return sid
