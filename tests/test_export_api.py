"""Exports started over REST (the console's export button): progress, then a zip to download."""

from __future__ import annotations

import asyncio
import io
import json
import time
import zipfile

import pytest

from clients.simulator.demo import run_simulated_session
from server.process import HTTPError


async def test_an_export_runs_in_the_background_and_downloads_as_a_zip(server_factory, tmp_path):
    server = server_factory(time_scale=60.0)
    sid, result = await run_simulated_session(server, mode="vr", code="P01", seed=4)
    assert result.session_ended == "completed"
    job = server.api("POST", "/api/exports", {"sessions": [sid]})
    assert job["status"] == "running"
    deadline = time.monotonic() + 120
    while (job := server.api("GET", f"/api/exports/{job['id']}"))["status"] == "running":
        assert time.monotonic() < deadline
        await asyncio.sleep(0.2)
    assert job["status"] == "done", job
    answered = [
        p for p in server.api("GET", f"/api/sessions/{sid}/prompts") if p["outcome"] == "answered"
    ]
    assert job["samples"] == job["done"] == job["total"] == len(answered) > 0
    archive = zipfile.ZipFile(
        io.BytesIO(server.api("GET", f"/api/exports/{job['id']}/download", raw=True))
    )
    manifest = json.loads(archive.read("manifest.json"))
    assert manifest["counts"]["samples"] == len(answered)
    assert "features/facial.npy" in archive.namelist()


def test_export_errors_are_stable(live_server):
    with pytest.raises(HTTPError) as info:
        live_server.api("POST", "/api/exports", {"sessions": ["se_nope"]})
    assert (info.value.status, info.value.body["detail"]) == (404, "session_not_found")
    with pytest.raises(HTTPError) as info:
        live_server.api("GET", "/api/exports/ex_nope")
    assert (info.value.status, info.value.body["detail"]) == (404, "export_not_found")
