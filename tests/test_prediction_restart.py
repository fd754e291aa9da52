"""Live prediction across a server restart (docs/prediction.md, "After a restart"): a session's
model is stored with it; the rebuilt session predicts with the same file again, or, when the file
is gone or changed, runs on without prediction and says so in its event log, the server's log,
the session API and the console."""

from __future__ import annotations

import asyncio
import json

import numpy as np

from server.clock import ManualClock
from server.prediction import decode_arrays
from storage.dataset import load_dataset
from storage.db import Database
from storage.export import export_dataset
from storage.mcapfile import read_records
from storage.model import load_model
from storage.synthetic import synthetic_live_model
from tests.inproc import SECOND, running_app
from tests.sessions import one_task_study, started_session, until
from tests.timeouts import timeout

TREES = 10
QUESTIONS = {"competence", "surprise", "intention"}


def test_a_rebuilt_session_predicts_again_with_the_model_it_was_created_with(tmp_path, caplog):
    """In-process: the model row is written with the session; after a restart the same file
    (same SHA-256) starts the session's worker again, and the console's strip keeps the prompts
    the session had."""
    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    data = tmp_path / "data"
    with running_app(data) as first:
        sid, _ = first.session("vr", model=str(path))
        model = first.api("GET", f"/api/sessions/{sid}")["model"]
        assert model == {
            "path": str(path.resolve()),
            "sha256": load_model(path).sha256,
            "status": "predicting",
            "reason": None,
            "ready": model["ready"],  # False until the prediction process has read the model
        }
        model = first.wait_for(
            lambda: (m := first.api("GET", f"/api/sessions/{sid}")["model"])["ready"] and m,
            60,
            what="the prediction process ready",
        )
        assert model["status"] == "predicting"
        first.api("POST", f"/api/sessions/{sid}/start")
        first.clock.advance(3 * SECOND)
        stopped_at = first.clock.now()
    db = Database(f"sqlite:///{data / 'sean-together.db'}")
    stored = db.session_model(session_id=sid)
    db.close()
    assert (stored.path, stored.sha256) == (model["path"], model["sha256"])

    clock = ManualClock(start=stopped_at + 3600 * SECOND)
    with (
        caplog.at_level("WARNING", logger="sean_together.hub"),
        running_app(data, clock=clock) as again,
    ):
        session = again.api("GET", f"/api/sessions/{sid}")
        assert session["state"]["phase"] == "paused"
        assert session["model"]["status"] == "predicting"
        prediction = again.hub.runner(sid).prediction
        assert prediction is not None and sid in again.hub.predictions.sessions
        assert prediction.sha256 == stored.sha256
        events = again.api("GET", f"/api/sessions/{sid}/events")
        assert "prediction_unavailable" not in {e["kind"] for e in events}
        console = again.console(sid)
        snapshot = console.expect("world")["predictions"]
        assert snapshot["unavailable"] is None and set(snapshot["questions"]) == QUESTIONS
        # The worker read the first part's effects (the task's start), and the recovery pause
        # (active time 0: nothing was logged after the start) reached it.
        _, records = read_records(data / "recordings" / f"{sid}.mcap")
        recorded = sum(c.topic == "/protocol/effects" for c, _ in records)
        assert recorded >= 1
        again.wait_for(
            lambda: prediction.predictor.history_effects == recorded, 30, what="the history"
        )
        assert prediction.pauses == [0]
        again.api("POST", f"/api/sessions/{sid}/abort")
        again.wait_for(lambda: sid not in again.hub.predictions.sessions, what="the session's end")
        assert again.api("GET", f"/api/sessions/{sid}")["model"]["status"] == "not_running"
    assert any("live prediction restarted" in r.getMessage() for r in caplog.records)


def test_a_model_file_replaced_or_gone_leaves_the_rebuilt_session_without_prediction(
    tmp_path, caplog
):
    """Never a crash, never a silent difference: the session comes back, prediction off, and
    the reason is in the event log, the server's log, the session API and the console."""
    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    data = tmp_path / "data"
    with running_app(data) as first:
        changed, _ = first.session("vr", model=str(path))
        gone_path = tmp_path / "gone.skops"
        gone_path.write_bytes(path.read_bytes())
        gone, _ = first.session("vr", model=str(gone_path))
        for sid in (changed, gone):
            first.api("POST", f"/api/sessions/{sid}/start")
        first.clock.advance(2 * SECOND)
        stopped_at = first.clock.now()
        was = load_model(path).sha256
    other = synthetic_live_model(tmp_path / "other", trees=TREES + 1)
    path.write_bytes(other.read_bytes())  # same name, another model
    gone_path.unlink()

    clock = ManualClock(start=stopped_at + 3600 * SECOND)
    with (
        caplog.at_level("ERROR", logger="sean_together.hub"),
        running_app(data, clock=clock) as again,
    ):
        for sid, needle in (
            (changed, "the file changed since the session was created (sha256 "),
            (gone, "no such model file"),
        ):
            session = again.api("GET", f"/api/sessions/{sid}")
            assert session["state"]["phase"] == "paused"  # rebuilt all the same
            model = session["model"]
            assert model["status"] == "unavailable", model
            assert needle in model["reason"], model
            assert again.hub.runner(sid).prediction is None
            note = again.api("GET", f"/api/sessions/{sid}/events")[-1]
            assert note["kind"] == "prediction_unavailable" and not note["engine"]
            assert note["payload"]["reason"] == model["reason"]
            assert any(sid in r.getMessage() and needle in r.getMessage() for r in caplog.records)
            console = again.console(sid)
            snapshot = console.expect("world")["predictions"]
            assert snapshot["unavailable"] == model["reason"] and snapshot["questions"] == []
        # The session itself goes on: resumed and ended as any other.
        again.api("POST", f"/api/sessions/{changed}/resume")
        again.api("POST", f"/api/sessions/{changed}/end")
        model = again.api("GET", f"/api/sessions/{changed}")["model"]
        assert model["status"] == "unavailable" and was in model["reason"]  # as it ran


async def test_a_killed_server_predicts_on_with_the_exports_features(server_factory, tmp_path):
    """A real server, SIGKILLed mid-session and started again on the same data: the rebuilt
    session predicts with its model from where the recording left off (the worker reads the
    earlier part back), so every prompt's live features, before and after the restart, are the
    export's features of the whole recording, number for number."""

    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    server = server_factory(time_scale=10.0, data_dir=tmp_path / "data")
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    body = {"mode": "vr", "study_id": study["id"], "seed": 12, "model": str(path)}
    sid, simulation = await started_session(server, body, seed=12)

    def answered() -> list[str]:
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        return [p["prompt_id"] for p in prompts if p["outcome"] == "answered"]

    def two_answered() -> list[str] | None:
        got = answered()
        return got if len(got) >= 2 else None

    before = await until(two_answered, 60, "two answers")
    answered_at = max(p["active_ns"] for p in server.api("GET", f"/api/sessions/{sid}/prompts"))

    def running_on() -> dict | None:
        state = server.api("GET", f"/api/sessions/{sid}")["state"]
        return state if state["active"] >= answered_at + 2 * SECOND else None

    # Paused (a logged event) between two prompts, then killed: the active time the rebuilt
    # session goes on from lies inside the next prompt's window.
    assert (await until(running_on, 30, "active time on"))["phase"] == "running"
    server.api("POST", f"/api/sessions/{sid}/pause")
    server.kill()
    server.start()  # the same port and data folder: the simulator reconnects
    session = server.api("GET", f"/api/sessions/{sid}")
    assert session["model"]["status"] == "predicting", session["model"]
    assert session["state"]["phase"] == "paused"
    restarted_at = session["state"]["active"]
    # The reconnected world stamps its first frames with its estimate of the first server's
    # (time-scaled) clock, seconds ahead of this one's, until its clock report: frames out of
    # order, which no window can take as the export does. Resumed once they lie in the pause.
    await until(
        lambda: any(
            c["role"] == "world" and c["clock_synced"]
            for c in server.api("GET", f"/api/sessions/{sid}/streams")["clients"]
        ),
        30,
        "the world's clock report",
    )
    synced_at = server.api("GET", "/api/health", auth=False)["server_time"]
    await until(
        lambda: (
            server.api("GET", "/api/health", auth=False)["server_time"] > synced_at + 20 * SECOND
        ),
        30,
        "the server clock past the early stamps",
    )
    resumed_at = server.api("GET", "/api/health", auth=False)["server_time"]
    server.api("POST", f"/api/sessions/{sid}/resume")
    result = await asyncio.wait_for(simulation, timeout(120))
    assert result.session_ended == "completed" and result.reconnects >= 1, result

    def predicted() -> list[dict] | None:
        """The prompts once each answered one has its prediction: the last ones are stored
        moments after the end, and a prediction process that started with the session (or the
        rebuilt one) takes seconds to import scikit-learn and read the model first."""
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        done = [p for p in prompts if p["outcome"] == "answered"]
        return prompts if all(p["prediction"] for p in done) else None

    prompts = await until(predicted, 30, "the predictions of the answered prompts")
    server.stop()

    done = [p for p in prompts if p["outcome"] == "answered"]
    assert len(done) >= 3
    for p in done:  # predicted at the opening, before the restart or after it
        assert set(p["prediction"] or {}) == QUESTIONS, p
        assert p["prediction"]["competence"]["window_active_ns"] == p["active_ns"]

    export_dataset(
        server.data_dir, tmp_path / "out", sessions=[sid], progress=False, warn=lambda _m: None
    )
    ds = load_dataset(tmp_path / "out")
    inputs: dict[str, dict] = {}
    parts = sorted((server.data_dir / "recordings").glob(f"{sid}*.mcap"))
    assert [p.name for p in parts] == [f"{sid}.1.mcap", f"{sid}.mcap"]
    for part in parts:
        _, stream = read_records(part)
        for channel, message in stream:
            if channel.topic == "/prediction/inputs":
                record = json.loads(message.data)
                inputs.setdefault(record["prompt_id"], decode_arrays(record["arrays"]))
    # A prompt answered after the restart whose window lies (partly) before it: its frames
    # there came from the first part, read back by the rebuilt session's worker.
    assert any(
        p["active_ns"] - 8 * SECOND < restarted_at for p in done if p["prompt_id"] not in before
    ), (restarted_at, before, [(p["prompt_id"], p["active_ns"]) for p in done])
    # The premise: after the resume, every stream's frames came in capture order.
    _, stream = read_records(parts[0])
    latest: dict[str, int] = {}
    for channel, message in stream:
        if channel.topic.startswith("/world/") and message.publish_time >= resumed_at:
            assert message.publish_time >= latest.get(channel.topic, 0), channel.topic
            latest[channel.topic] = message.publish_time
    assert ds.features["robot_pose_mask"].sum() >= 40
    for i, prompt_id in enumerate(ds.meta["prompt_id"].tolist()):
        live = inputs[prompt_id]
        for name, exported in ds.features.items():
            assert live[name].dtype == exported.dtype, name
            np.testing.assert_array_equal(live[name], exported[i], err_msg=f"{prompt_id} {name}")
