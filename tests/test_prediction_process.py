"""The prediction process (docs/prediction.md, "In the server"): one per server, shared by its
predicting sessions; when it dies mid-session, the session runs on without prediction and says
so, nothing else of it changes, and the next session with a model starts another process."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
from pathlib import Path

import numpy as np

from server.prediction_worker import Outcome, frame_message, read_message
from storage.mcapfile import read_records
from storage.model import Prediction
from storage.synthetic import synthetic_live_model
from tests.mcap_node import read_with_node
from tests.sessions import created, one_task_study, started_session, until
from tests.timeouts import timeout

TREES = 10


def children(pid: int) -> set[int]:
    """The processes a process started (any of its threads), from /proc."""
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:  # the thread ended meanwhile
            pass
    return found


def test_messages_are_framed_pickles_read_back_whole_or_not_at_all():
    outcome = Outcome(
        end=5 * 10**8,
        end_wall=2**62,
        prompt_id="p0001",
        predictions={"competence": Prediction(4, 0.1, False, {1: 0.05, 4: 0.9})},
        arrays={"robot_pose": np.arange(6, dtype=np.float32).reshape(2, 3)},
    )
    frames = [("robot_pose", 7, b'{"x":1.0}'), ("gaze", 8, b"{}")]
    wire = b"".join(frame_message(("outcome", "se_1", outcome)) + frame_message(("tick", 9, {})))
    wire_with_frames = b"".join(frame_message(("tick", 1, {"se_1": [frames, {"kind": "x"}]})))
    source = io.BytesIO(wire + wire_with_frames)
    kind, sid, got = read_message(source)
    assert (kind, sid, got.prompt_id, got.predictions) == (
        "outcome",
        "se_1",
        "p0001",
        {"competence": Prediction(4, 0.1, False, {1: 0.05, 4: 0.9})},
    )
    np.testing.assert_array_equal(got.arrays["robot_pose"], outcome.arrays["robot_pose"])
    assert read_message(source) == ("tick", 9, {})
    assert read_message(source) == ("tick", 1, {"se_1": [frames, {"kind": "x"}]})
    assert read_message(source) is None  # the end of the input
    assert read_message(io.BytesIO(wire[:-3])) is not None  # the first message is whole
    cut = io.BytesIO(wire_with_frames[:-1])
    assert read_message(cut) is None  # a message cut short is the end, never half a message


async def test_a_killed_prediction_process_leaves_the_session_running_without_it(
    server_factory, tmp_path
):
    """A real server, its prediction process SIGKILLed mid-session: the session runs to its
    end, every answer stored, and says that prediction is off (event log, API); its recording
    is complete; a new session with a model starts a new process that predicts."""

    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    server = server_factory(time_scale=10.0)
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    body = {"mode": "vr", "study_id": study["id"], "seed": 12, "model": str(path)}
    sid, simulation = await started_session(server, body, seed=12)

    def predicted() -> list[dict] | None:
        """The prompts, once one is answered and every answered one has its prediction (a
        prompt's is stored when its window's frames are in: on a busy machine, after its
        answer)."""
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        done = [p for p in prompts if p["outcome"] == "answered"]
        return prompts if done and all(p["prediction"] for p in done) else None

    before = await until(predicted, 60, "the answered prompts with their predictions")
    (worker,) = children(server.proc.pid)
    os.kill(worker, signal.SIGKILL)

    def off() -> dict | None:
        model = server.api("GET", f"/api/sessions/{sid}")["model"]
        return model if model["status"] == "unavailable" else None

    model = await until(off, 10, "the session saying that prediction is off")
    assert "the prediction process ended (killed by SIGKILL)" in model["reason"], model
    note = next(
        e
        for e in server.api("GET", f"/api/sessions/{sid}/events")
        if e["kind"] == "prediction_unavailable"
    )
    assert note["payload"]["reason"] == model["reason"] and not note["engine"]
    assert note["payload"]["sha256"] == model["sha256"]

    result = await asyncio.wait_for(simulation, timeout(120))
    assert result.session_ended == "completed", result
    prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
    assert len(prompts) > len(before)  # prompts opened after the kill
    assert all(p["outcome"] == "answered" for p in prompts), prompts
    assert all(p["prediction"] for p in before if p["outcome"] == "answered")
    assert prompts[-1]["prediction"] is None  # opened after the kill: no prediction
    session = server.api("GET", f"/api/sessions/{sid}")
    assert session["status"] == "ended" and session["model"]["status"] == "unavailable"
    assert "killed by SIGKILL" in server.log()

    # The next session with a model starts a process of its own, and predicts.
    again = created(server, "/api/sessions", {**body, "seed": 13})["id"]
    assert server.api("GET", f"/api/sessions/{again}")["model"]["status"] == "predicting"
    new = await until(lambda: children(server.proc.pid), 30, "a new prediction process")
    assert worker not in new
    server.api("POST", f"/api/sessions/{again}/abort")
    server.stop()

    # The recording of the first session is complete (read by its index, @mcap/core under Node),
    # with the predictions made before the kill.
    recording = server.data_dir / "recordings" / f"{sid}.mcap"
    channels = read_with_node(recording)["indexed"]["channels"]
    assert channels["/prediction/competence"]["count"] > 0
    predicted_before = sum(1 for p in before if p["prediction"])
    assert predicted_before <= channels["/prediction/inputs"]["count"] < len(prompts)
    _, records = read_records(recording)
    kinds = [json.loads(m.data)["kind"] for c, m in records if c.topic == "/protocol/effects"]
    assert kinds[-1] == "session_ended"


def test_a_prediction_process_that_stops_taking_frames_is_stopped_and_its_sessions_say_so(
    tmp_path, monkeypatch
):
    """In-process: the process stops reading (SIGSTOP), the frames queue in the pipe's
    transport; above the bound it is killed, and its session runs on without prediction."""
    import server.prediction as prediction
    from tests.inproc import SECOND, running_app

    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    monkeypatch.setattr(prediction, "MAX_BACKLOG", 2**20)
    with running_app(tmp_path / "data") as app:
        sid, _ = app.session("vr", model=str(path))
        app.api("POST", f"/api/sessions/{sid}/start")
        runner, process = app.hub.runner(sid), app.hub.predictions
        app.wait_for(lambda: process.pid is not None, what="the prediction process")
        worker = process.pid
        os.kill(worker, signal.SIGSTOP)
        try:
            for i in range(40):  # 4 MB (the pipe holds 64 kB), fed as the ingest path does
                frame = b"[%d" % i + b",0" * 50_000 + b"]"  # each its own bytes, 100 kB
                process.sessions[sid].predictor.frames([("robot_pose", app.clock.now(), frame)])
            model = app.wait_for(
                lambda: (
                    (m := app.api("GET", f"/api/sessions/{sid}")["model"])["status"]
                    == "unavailable"
                    and m
                ),
                what="the session saying that prediction is off",
            )
        finally:
            try:
                os.kill(worker, signal.SIGCONT)
            except ProcessLookupError:
                pass
        assert "MiB behind the sessions' frames and was stopped" in model["reason"], model
        assert runner.prediction is None and process.pid is None
        note = app.api("GET", f"/api/sessions/{sid}/events")[-1]
        assert note["kind"] == "prediction_unavailable"
        assert note["payload"]["reason"] == model["reason"]
        app.clock.advance(2 * SECOND)  # the session goes on, and ends as any other
        app.api("POST", f"/api/sessions/{sid}/end")
        app.wait_for(lambda: runner.recorder.closed, what="the recording completed")
