"""kill -9 in the middle of a session: what had reached the server survives, the recording is
made whole on restart (and reads in an independent implementation), and the session resumes."""

from __future__ import annotations

import asyncio
import time

from mcap.reader import make_reader

from clients.simulator.client import run_simulation
from storage.recovery import is_complete
from tests.mcap_node import assert_node_reads_it_all
from tests.studies import study_toml

# Real time (clock x1), so "at most 1 s lost" means one real second; behaviours are short so that
# prompts come within seconds.
FAST = study_toml(
    behaviours={
        "nav_stack": {"duration_s": 3.0},
        "spinning": {"duration_s": 2.0},
        "wrong_way": {"duration_s": 2.0},
    },
    pauses={"before_s": 0.5, "after_s": 1.0},
)


async def test_kill_9_loses_at_most_a_second_of_frames_and_no_acknowledged_answer(
    server_factory, tmp_path
):
    data = tmp_path / "data"
    server = server_factory(time_scale=1.0, data_dir=data)
    study = server.api("POST", "/api/studies", text_body=FAST)["id"]
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "study_id": study, "seed": 5})["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    simulation = asyncio.create_task(
        run_simulation(server.ws_url, world_token=creds["world_token"], mode="vr", seed=2)
    )
    deadline = time.monotonic() + 20  # until the world has connected (no fixed sleep)
    while not any(
        c["role"] == "world" for c in server.api("GET", f"/api/sessions/{sid}/streams")["clients"]
    ):
        assert not simulation.done() and time.monotonic() < deadline, "the world did not connect"
        await asyncio.sleep(0.01)
    server.api("POST", f"/api/sessions/{sid}/start")
    deadline = time.monotonic() + 60
    while (
        len(
            answered_before := [
                p["prompt_id"]
                for p in server.api("GET", f"/api/sessions/{sid}/prompts")
                if p["outcome"] == "answered"
            ]
        )
        < 2
    ):
        assert time.monotonic() < deadline, "no answers"
        await asyncio.sleep(0.1)
    await asyncio.sleep(1.3)  # frames keep flowing; stop between flushes at a random-ish point
    server.kill()
    killed_at = time.time_ns()
    simulation.cancel()  # it would keep trying to reconnect
    await asyncio.gather(simulation, return_exceptions=True)
    recording = data / "recordings" / f"{sid}.mcap"
    assert not is_complete(recording), "a killed server cannot have finished the file"

    again = server_factory(time_scale=1.0, data_dir=data)
    assert is_complete(recording) and recording.with_name(recording.name + ".damaged").exists()
    assert "recovered unfinished recording" in again.log()

    # Every acknowledged answer and every protocol event is in the database.
    prompts = again.api("GET", f"/api/sessions/{sid}/prompts")
    answered = [p for p in prompts if p["outcome"] == "answered"]
    assert set(answered_before) <= {p["prompt_id"] for p in answered}
    assert all(len(p["answers"]) == 3 for p in answered)
    events = again.api("GET", f"/api/sessions/{sid}/events")
    assert [e["seq"] for e in events] == list(range(len(events)))

    # Frames: no hole anywhere, and the newest one that survived was captured less than 1 s
    # before the kill.
    with open(recording, "rb") as handle:
        seqs: dict[str, list[int]] = {}
        newest = 0
        for _, channel, message in make_reader(handle).iter_messages():
            if channel.topic in ("/world/robot_pose", "/world/gaze", "/world/face"):
                seqs.setdefault(channel.topic, []).append(message.sequence)
                newest = max(newest, message.publish_time)
    for topic, values in seqs.items():
        assert sorted(values) == list(range(len(values))), topic
    assert killed_at - newest < 1_000_000_000, f"lost {(killed_at - newest) / 1e9:.3f} s"

    assert_node_reads_it_all(recording)

    # The session resumes from its event log.
    state = again.api("GET", f"/api/sessions/{sid}")["state"]
    assert state["phase"] in ("paused", "prompting") and state["prompts_answered"] == len(answered)
