"""A full session, for real: the server on loopback, the simulator over websockets.

The end-to-end layer: one VR session with every part real. Both modes, robots, answers, skips,
pauses and restarts are covered in-process in tests/test_session_inproc.py and its neighbours."""

from __future__ import annotations

import asyncio
import json
from collections import Counter

from mcap.reader import make_reader

from protocol.engine import EVENT_ADAPTER, Engine, Phase
from protocol.study import parse_study
from tests.sessions import started_session
from tests.timeouts import timeout


async def test_a_simulated_session_answers_every_prompt_once_and_its_log_replays(server_factory):
    mode = "vr"
    server = server_factory(time_scale=60.0)
    body = {"mode": mode, "participant_code": "SIM", "seed": 11}
    sid, simulation = await started_session(server, body, seed=3, seconds=240)
    result = await asyncio.wait_for(simulation, timeout(240))

    final = server.api("GET", f"/api/sessions/{sid}")
    assert final["status"] == "ended" and final["ended_reason"] == "completed"
    assert result.session_ended == "completed" and result.tasks_finished == 4
    assert result.errors_received == 0, result.error_codes

    prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
    assert prompts and all(p["outcome"] == "answered" for p in prompts)
    for p in prompts:
        assert sorted(a["question_id"] for a in p["answers"]) == [
            "competence",
            "intention",
            "surprise",
        ]
        assert all(1 <= a["rating"] <= 5 for a in p["answers"])
        assert {a["role"] for a in p["answers"]} == {"world" if mode == "vr" else "phone"}
    assert len({p["prompt_id"] for p in prompts}) == len(prompts) == result.prompts_answered

    # The event log alone rebuilds the final state.
    events = server.api("GET", f"/api/sessions/{sid}/events")
    study = parse_study(server.api("GET", "/api/studies/default")["toml"])
    replayed = Engine.replay(
        study,
        final["seed"],
        [EVENT_ADAPTER.validate_python(e["payload"]) for e in events if e["engine"]],
    )
    state = replayed.state
    assert state.phase is Phase.ENDED and state.ended_reason == final["ended_reason"]
    assert state.prompt_count == len(prompts)
    assert state.active == final["state"]["active"]
    assert state.task_index == final["state"]["task_index"] == 3

    # Every frame the server acknowledged by recording it is in the MCAP file, per stream.
    with open(final["recording"], "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        counts = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
        assert counts["/protocol/prompts"] == len(prompts)
        answers = [
            json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/protocol/answers"])
        ]
        # A resent answer (say, the ack was slow) is recorded as a duplicate, never stored twice.
        assert sorted(a["prompt_id"] for a in answers if not a["duplicate"]) == sorted(
            p["prompt_id"] for p in prompts
        )
        seqs: dict[str, list[int]] = {}
        for _, channel, message in reader.iter_messages(
            topics=[f"/world/{name}" for name in result.frames_sent]
        ):
            seqs.setdefault(channel.topic, []).append(message.sequence)
        for stream, sent in result.frames_sent.items():
            recorded = sorted(seqs.get(f"/world/{stream}", []))
            # No frame is lost or doubled in the middle of a stream...
            assert recorded == list(range(len(recorded))), stream
            # ...only those still in flight when the session ended (the server then closes).
            assert 0 <= sent - len(recorded) <= max(2, 0.02 * sent), (stream, sent, len(recorded))
        kinds = Counter(
            json.loads(m.data)["kind"]
            for _, _, m in reader.iter_messages(topics=["/protocol/effects"])
        )
        assert kinds["task_started"] == kinds["task_ended"] == 4
