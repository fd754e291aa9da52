"""A server killed mid-session (SIGKILL) comes back with the session rebuilt from its event log."""

from __future__ import annotations

from tests.wsclient import RATINGS, Client, answer_prompts, now_ns


async def test_a_killed_server_rebuilds_the_session_and_it_can_be_resumed(server_factory, tmp_path):
    data = tmp_path / "data"
    server = server_factory(data_dir=data)
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "seed": 9})["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    first = await answer_prompts(world, 2)
    before = server.api("GET", f"/api/sessions/{sid}")["state"]
    server.kill()

    again = server_factory(data_dir=data)
    session = again.api("GET", f"/api/sessions/{sid}")
    state = session["state"]
    assert state["task_index"] == before["task_index"] == 0
    assert state["prompts_answered"] == 2
    # It was running (or already prompting); the rebuilt session waits for the experimenter.
    assert state["phase"] in ("paused", "prompting")
    events = again.api("GET", f"/api/sessions/{sid}/events")
    assert events[-1]["kind"] == "recovered" and not events[-1]["engine"]
    assert [e["seq"] for e in events] == list(range(len(events)))
    # Answers acknowledged before the kill are all there, once each.
    prompts = again.api("GET", f"/api/sessions/{sid}/prompts")
    assert [p["prompt_id"] for p in prompts if p["outcome"] == "answered"] == first
    assert all(len(p["answers"]) == 3 for p in prompts if p["outcome"] == "answered")

    world = await Client.open(again.ws_url, role="world", token=creds["world_token"])
    if state["phase"] == "paused":
        again.api("POST", f"/api/sessions/{sid}/resume")
        later = await answer_prompts(world, 1)
    else:  # the open prompt comes back with the welcome, to be answered
        open_prompt = world.welcome["state"]["prompt"]["id"]
        await world.send(
            {"type": "answer", "prompt_id": open_prompt, "ratings": RATINGS, "tapped_at": now_ns()}
        )
        assert (await world.expect("answer_ack", prompt_id=open_prompt))["duplicate"] is False
        later = [open_prompt]
    assert int(later[0][1:]) > int(first[-1][1:])
    # The recording goes on in a new part; the first part stays where it was.
    parts = sorted(p.name for p in (data / "recordings").glob(f"{sid}*.mcap"))
    assert parts == [f"{sid}.1.mcap", f"{sid}.mcap"]
