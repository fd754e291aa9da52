"""The FastAPI application: REST routes, the websocket, the phone page and the console.

The database and the hub are created in the lifespan, never at import time.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import sys
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from server import api, ws
from server.auth import setup_auth
from server.clock import Clock, ServerClock
from server.exports import Exports
from server.hub import Hub
from server.loopwatch import LoopWatch
from server.prediction import preload
from server.settings import Settings, get_settings
from storage.db import Database
from storage.recovery import recover_directory

log = logging.getLogger("sean_together")

ROOT = Path(__file__).resolve().parent.parent
PHONE_DIR = ROOT / "clients" / "mobile_survey"
CONSOLE_DIR = Path(__file__).resolve().parent / "console"


# The event loop shares the GIL with the recorder's writer thread (and the SQLite checkpointer
# and the live predictor). When the loop releases the GIL for a moment (every database call,
# every socket write), a thread that takes it keeps it until it blocks or for the switch
# interval: Python's default, 5 ms, is how late that makes a due pause. 0.1 ms bounds the wait
# at the cost of more thread switches: a step's commit lets the GIL go five or six times, and at
# 0.5 ms its p90 under bench/prompt_latency.py's load was 0.67-0.68 ms, at 0.1 ms 0.48-0.50 ms
# (median the same, 0.30 ms; server CPU per frame the same).
SWITCH_INTERVAL_S = 0.0001


def create_app(settings: Settings | None = None, *, clock: Clock | None = None) -> FastAPI:
    """`clock`: the sessions' clock (tests pass a `ManualClock`); default the server clock."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.recordings_dir.mkdir(parents=True, exist_ok=True)
        db = Database(settings.db_url)
        configured = (
            settings.experimenter_token.get_secret_value() if settings.experimenter_token else None
        )
        auth, tokens, generated = setup_auth(db, configured)
        if generated:
            # Printed once: only its hash is stored.
            print(
                f"experimenter token (shown once, keep it): {generated}",
                file=sys.stderr,
                flush=True,
            )
        hub = Hub(
            settings=settings,
            db=db,
            auth=auth,
            tokens=tokens,
            clock=clock or ServerClock(settings.time_scale, not_before=db.last_event_at()),
        )
        hub.ensure_default_study()
        if settings.model is not None:  # before any session, the rebuilt ones included
            preload(settings.model)
            await hub.predictions.preload(settings.model)  # the process reads it now too
        for done in recover_directory(settings.layout):
            log.warning(
                "recovered unfinished recording %s (%d messages; %s); the original is kept as %s",
                done.path,
                done.messages,
                done.damage,
                done.damaged,
            )
        # What exists now (the imported modules, about 100,000 objects; with a model, 220,000
        # more) lives as long as the server: out of the collector's sight, a full collection
        # takes microseconds instead of the 70-80 ms that it would stall the event loop (and
        # every due pause) for. Before any session (the rebuilt ones included): nothing frozen
        # is a session's, whose cycles would never be collected.
        gc.collect()
        gc.freeze()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        hub.recover()
        app.state.hub = hub
        app.state.exports = Exports(settings)
        app.state.loop_watch = watch = LoopWatch(asyncio.get_running_loop())
        watch.start()
        try:
            yield
        finally:
            watch.stop()
            await hub.shutdown()
            db.close()

    app = FastAPI(
        title="sean-together",
        version="0.1.0",
        lifespan=lifespan,
        description="Run SEAN TOGETHER studies: sessions, prompts, answers, recordings.",
    )
    app.include_router(api.router)
    app.include_router(ws.router)
    app.mount("/m", StaticFiles(directory=PHONE_DIR, html=True, check_dir=False), name="phone")
    app.mount(
        "/console", StaticFiles(directory=CONSOLE_DIR, html=True, check_dir=False), name="console"
    )

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/console/")

    return app
