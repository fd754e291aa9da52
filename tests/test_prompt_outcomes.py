"""Prompt outcomes decided by the server: timed out, and missed while the participant was away."""

from __future__ import annotations

import asyncio

from protocol.study import default_study_text
from tests.wsclient import Client


def study_with_timeout(server, seconds: float) -> str:
    text = default_study_text().replace("timeout_s = 0.0", f"timeout_s = {seconds}")
    return server.api("POST", "/api/studies", text_body=text)["id"]


async def wait_for_outcome(server, sid, count, seconds=20.0):
    for _ in range(int(seconds / 0.05)):
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        if len([p for p in prompts if p["outcome"]]) >= count:
            return prompts
        await asyncio.sleep(0.05)
    raise AssertionError(f"fewer than {count} closed prompts: {prompts}")


async def test_an_unanswered_prompt_times_out_while_the_phone_is_connected(live_server):
    study = study_with_timeout(live_server, 20.0)  # 0.5 s at 40x
    sid = live_server.api("POST", "/api/sessions", {"mode": "real", "study_id": study})["id"]
    creds = live_server.api("GET", f"/api/sessions/{sid}/credentials")
    phone = await Client.open(live_server.ws_url, role="phone", token=creds["phone_token"])
    live_server.api("POST", f"/api/sessions/{sid}/start")
    prompt = (await phone.expect("prompt", 10))["prompt"]
    closed = await phone.expect("prompt_closed", 10, prompt_id=prompt["id"])
    assert closed["outcome"] == "timed_out"
    prompts = await wait_for_outcome(live_server, sid, 1)
    assert prompts[0]["outcome"] == "timed_out" and prompts[0]["answers"] == []


async def test_a_prompt_whose_time_runs_out_while_the_phone_is_away_is_missed(live_server):
    study = study_with_timeout(live_server, 20.0)
    sid = live_server.api("POST", "/api/sessions", {"mode": "real", "study_id": study})["id"]
    live_server.api("POST", f"/api/sessions/{sid}/start")  # no phone ever connects
    prompts = await wait_for_outcome(live_server, sid, 2)
    assert [p["outcome"] for p in prompts[:2]] == ["missed", "missed"]
    # A missed prompt is never a rating, and the schedule went on.
    assert all(p["answers"] == [] for p in prompts)
    assert live_server.api("GET", f"/api/sessions/{sid}")["state"]["phase"] != "ended"
