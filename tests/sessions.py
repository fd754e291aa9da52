"""Short simulated sessions on a live server, for the export's tests: a one-task study and one
session run by the simulator as SEAN (and, in real mode, its phone)."""

from __future__ import annotations

import asyncio
import json
import time
import urllib.error
import urllib.request

from tests.studies import default_study_data, study_toml
from tests.timeouts import timeout


async def until(condition, seconds: float, what: str):
    """`condition()`'s value once truthy (asked off the event loop), within `seconds`."""
    deadline = time.monotonic() + timeout(seconds)
    while not (value := await asyncio.to_thread(condition)):
        assert time.monotonic() < deadline, f"{what} did not hold within {seconds} s"
        await asyncio.sleep(0.05)
    return value


def post(server, path: str, body: dict) -> tuple[int, dict]:
    """POST with time for the server's first model file: reading it imports skops and the
    types it trusts, seconds on a busy machine. Its status and JSON body."""
    request = urllib.request.Request(
        server.base_url + path,
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json", "Authorization": f"Bearer {server.token}"},
    )
    try:
        with urllib.request.urlopen(request, timeout=timeout(60)) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def created(server, path: str, body: dict) -> dict:
    """`post`, which must succeed: its JSON body."""
    status, reply = post(server, path, body)
    assert status in (200, 201), (status, reply)
    return reply


async def started_session(server, body: dict, *, seed: int, seconds: float = 60):
    """A session created with `body` (POST /api/sessions), its world (and in real mode its
    phone) simulated with seed `seed`, giving up after `seconds` (times the test timeout
    scale), and the session started once the world is connected: its id and the simulation's
    task. A session with a model starts once the prediction process is ready for it
    (`model.ready`)."""
    from clients.simulator.client import run_simulation

    sid = created(server, "/api/sessions", body)["id"]
    if body.get("model"):
        await until(
            lambda: server.api("GET", f"/api/sessions/{sid}")["model"]["ready"],
            60,
            "the prediction process ready",
        )
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    simulation = asyncio.create_task(
        run_simulation(
            server.ws_url,
            world_token=creds["world_token"],
            phone_token=creds["phone_token"],
            mode=body.get("mode", "vr"),
            seed=seed,
            give_up_after_s=timeout(seconds),
        )
    )
    await until(
        lambda: (
            simulation.done()
            or any(
                e["kind"] == "client_connected"
                for e in server.api("GET", f"/api/sessions/{sid}/events")
            )
        ),
        30,
        "the world's connection",
    )
    assert not simulation.done(), simulation  # the simulator gave up before it connected
    server.api("POST", f"/api/sessions/{sid}/start")
    return sid, simulation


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
    body = {"mode": mode, "study_id": study_id, "participant_code": code, "seed": seed, **create}
    sid, simulation = await started_session(
        server, body, seed=seed if sim_seed is None else sim_seed, seconds=seconds
    )
    result = await asyncio.wait_for(simulation, timeout(seconds))
    assert result.session_ended == "completed", result
    return sid
