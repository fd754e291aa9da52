"""Live prediction (issue 13, docs/prediction.md) on a real server: a model trained on one
simulated session's export predicts the next session live; the features the server computed at
every prompt's opening are the export's features of that prompt, number for number; the
predictions are on /prediction/<question> in the recording and next to the answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from server.prediction import CLOSE_TIMEOUT_S, decode_arrays
from storage.dataset import load_dataset
from storage.export import export_dataset
from storage.mcapfile import read_records
from storage.model import TRUSTED_TYPES, ModelError, load_model, train
from storage.synthetic import synthetic_live_model, write_synthetic_export
from tests.mcap_node import read_with_node
from tests.sessions import one_task_study, post, run_session, until

TREES = 10  # the paper's 100 where the model's quality matters; here its plumbing does


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic") / "export"
    return load_dataset(write_synthetic_export(out, participants=3, per_participant=8))


@pytest.fixture(scope="module")
def model(synthetic):
    return train(synthetic, feature_set="nav+facial", trees=TREES)


def test_a_model_file_round_trips_and_predicts_what_it_learned(synthetic, model, tmp_path):
    path = model.save(tmp_path / "m.skops")
    loaded = load_model(path)
    assert loaded.question_ids == ["competence", "surprise", "intention"]
    assert loaded.questions[0]["low_ratings"] == [1, 2]
    window = {name: a[0] for name, a in synthetic.features.items()}
    got = loaded.predict(window)
    want = model.predict(window)
    assert got == want
    truth = int(synthetic.ratings("competence")[0])
    assert got["competence"].rating == truth  # a training sample with a planted signal
    p = got["competence"]
    assert abs(sum(p.probabilities.values()) - 1) < 1e-5
    assert p.p_low == pytest.approx(p.probabilities[1] + p.probabilities[2], abs=1e-5)
    forest = loaded.forests["surprise"]  # the one-row fast path is the forest's own answer
    proba = forest.predict_proba(loaded.inputs(window))[0]
    assert [got["surprise"].probabilities[int(c)] for c in forest.classes_] == pytest.approx(
        proba.tolist(), abs=1e-6
    )


def test_a_model_file_with_code_in_it_is_refused(tmp_path):
    import skops.io as sio

    path = tmp_path / "evil.skops"
    sio.dump({"format": "sean-together-model/1", "x": print}, path)  # a function to call
    with pytest.raises(
        ModelError, match="refused, it holds types a model file does not: builtins.print"
    ):
        load_model(path)
    (tmp_path / "junk.skops").write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="not a model file"):
        load_model(tmp_path / "junk.skops")
    with pytest.raises(ModelError, match="no such model file"):
        load_model(tmp_path / "missing.skops")
    assert "builtins.eval" not in TRUSTED_TYPES


def test_a_model_that_does_not_fit_the_session_is_refused(model):
    questions = [{"id": q["id"], "low_ratings": q["low_ratings"]} for q in model.questions]
    with pytest.raises(ModelError, match="which the session's study does not ask"):
        model.check_fits(study_questions=questions[:2], mode="vr")
    other = [dict(q, low_ratings=[1]) if q["id"] == "surprise" else q for q in questions]
    with pytest.raises(ModelError, match="question surprise: the model was trained with low"):
        model.check_fits(study_questions=other, mode="vr")
    with pytest.raises(ModelError, match="facial stream"):
        model.check_fits(study_questions=questions, mode="real")
    # The synthetic export's crops are 9 px; a live session's (the model's options) 72 px.
    with pytest.raises(ModelError, match="window array occupancy"):
        model.check_fits(study_questions=questions, mode="vr")


async def test_the_server_predicts_live_with_the_exports_own_features(server_factory, tmp_path):
    server = server_factory(time_scale=40.0)
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    first = await run_session(server, study["id"], seed=11, code="P01")
    export_dataset(
        server.data_dir, tmp_path / "train", sessions=[first], progress=False, warn=lambda _m: None
    )
    model_path = train(load_dataset(tmp_path / "train"), trees=TREES).save(tmp_path / "m.skops")

    # Refused at creation, with a clear message: a missing file, a nav+facial model outside VR.
    for body, needle in (
        ({"model": str(tmp_path / "nope.skops"), "mode": "vr"}, "no such"),
        ({"model": str(model_path), "mode": "real"}, "facial stream"),
    ):
        status, reply = post(server, "/api/sessions", {"study_id": study["id"], **body})
        assert status == 422 and reply["detail"]["error"] == "model_unusable", reply
        assert needle in reply["detail"]["message"]

    sid = await run_session(server, study["id"], seed=12, code="P02", model=str(model_path))

    def predicted() -> list[dict] | None:
        """The prompts once each answered one has its prediction: the last ones are stored
        moments after the end (the prediction process's answer to it)."""
        prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
        done = [p for p in prompts if p["outcome"] == "answered"]
        return prompts if all(p["prediction"] for p in done) else None

    prompts = await until(predicted, 15, "the predictions of the answered prompts")
    server.stop()
    answered = [p for p in prompts if p["outcome"] == "answered"]
    assert len(answered) >= 3
    for p in answered:  # each answer next to the prediction made at the prompt's opening
        assert set(p["prediction"]) == {"competence", "surprise", "intention"}, p
        assert p["prediction"]["competence"]["window_active_ns"] == p["active_ns"]
        assert 1 <= p["prediction"]["surprise"]["rating"] <= 5

    export_dataset(
        server.data_dir, tmp_path / "out", sessions=[sid], progress=False, warn=lambda _m: None
    )
    ds = load_dataset(tmp_path / "out")
    inputs, series = {}, {}
    recording = server.data_dir / "recordings" / f"{sid}.mcap"
    _, stream = read_records(recording)
    for channel, message in stream:
        if channel.topic == "/prediction/inputs":
            record = json.loads(message.data)
            inputs[record["prompt_id"]] = decode_arrays(record["arrays"])
        elif channel.topic.startswith("/prediction/"):
            series.setdefault(channel.topic, []).append(json.loads(message.data))
    assert set(series) == {f"/prediction/{q}" for q in ("competence", "surprise", "intention")}
    # Every 0.5 s of active time, thinned at a clock 40 times too fast for one core.
    periodic = [m for m in series["/prediction/competence"] if m["prompt_id"] is None]
    ends = [m["window_active_s"] for m in periodic]
    assert len(periodic) >= 5 and ends == sorted(set(ends)), ends
    assert all(round(e * 2) == e * 2 for e in ends)
    assert all(1 <= m["rating"] <= 5 and 0 <= m["p_low"] <= 1 for m in periodic)
    # An independent reader (@mcap/core under Node) finds the channels, schemas and valid JSON.
    channels = read_with_node(recording)["indexed"]["channels"]
    for topic in [*series, "/prediction/inputs"]:
        c = channels[topic]
        assert c["schemaEncoding"] == "jsonschema" and c["messageEncoding"] == "json", topic
        assert c["badJson"] == 0 and c["count"] > 0, topic

    # The equivalence: the server's live features at each prompt are the exported sample's.
    assert ds.features["robot_pose_mask"].sum() >= 40 and ds.features["facial_mask"].any()
    for i, prompt_id in enumerate(ds.meta["prompt_id"].tolist()):
        live = inputs[prompt_id]
        assert set(live) == set(ds.features)
        for name, exported in ds.features.items():
            assert live[name].dtype == exported.dtype, name
            np.testing.assert_array_equal(live[name], exported[i], err_msg=f"{prompt_id} {name}")


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_prompt_predictions_are_a_table_an_existing_database_gains(backend, tmp_path, request):
    """Made by create_all next to tables that are already there (no migration), on both; as is
    the table of each session's model, written in the session's own transaction."""
    from sqlalchemy import inspect

    from storage.db import (
        Database,
        ParticipantRow,
        PredictionRow,
        SessionModelRow,
        SessionRow,
        make_engine,
    )

    if backend == "sqlite":
        url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    else:
        url = request.getfixturevalue("postgres").fresh_database("prediction_table")
    db = Database(url)
    db.add_study(study_id=f"st_{backend}", name="s", toml="", sha256="0")
    participant = ParticipantRow(id=f"pa_{backend}", code="P01")
    session = SessionRow(
        id=f"se_{backend}",
        study_id=f"st_{backend}",
        study_toml="",
        seed=1,
        mode="vr",
        time_scale=1.0,
        participant_id=participant.id,
    )
    db.create_session(session=session, participant=participant)
    with db.engine.begin() as connection:  # a database from before the tables
        PredictionRow.__table__.drop(connection)
        SessionModelRow.__table__.drop(connection)
    assert "prompt_prediction" not in inspect(db.engine).get_table_names()
    db.close()
    db = Database(url)
    tables = inspect(make_engine(url, create=False)).get_table_names()
    assert {"prompt_prediction", "session_model"} <= set(tables)
    with_model = SessionRow(**{**session.model_dump(), "id": f"se_{backend}_m"})
    db.create_session(
        session=with_model,
        participant=participant,
        model=SessionModelRow(session_id=with_model.id, path="/m.skops", sha256="cd" * 32),
    )
    stored = db.session_model(session_id=with_model.id)
    assert (stored.path, stored.sha256) == ("/m.skops", "cd" * 32)
    assert db.session_model(session_id=session.id) is None
    row = {
        "session_id": f"se_{backend}",
        "prompt_id": "p0001",
        "question_id": "competence",
        "rating": 4,
        "p_low": 0.25,
        "probabilities": '{"1": 0.05}',
        "window_end_ns": 2**62,
        "window_active_ns": 8_000_000_000,
        "predicted_at_ns": 2**62 + 5,
        "model_sha256": "ab",
    }
    db.add_prompt_predictions(rows=[PredictionRow(**row)])
    db.add_prompt_predictions(rows=[PredictionRow(**{**row, "rating": 1})])  # kept: the first
    stored = db.prompt_predictions(session_id=f"se_{backend}")
    assert [(r.rating, r.window_end_ns) for r in stored] == [(4, 2**62)]
    db.close()


def test_session_creation_checks_the_model_strictly(tmp_path):
    """In-process (tests/inproc.py): `model` is a string or nothing; a model that does not fit
    the study is refused before a session exists; one that fits predicts
    in the server's prediction process, until the session's end."""
    from protocol.study import default_study_text
    from tests.inproc import running_app

    path = synthetic_live_model(tmp_path / "model", trees=TREES)
    with running_app(tmp_path / "data") as app:
        for bad in (5, True, "", ["x"]):
            app.api("POST", "/api/sessions", {"mode": "vr", "model": bad}, status=422)
        other = default_study_text().replace("low_ratings = [4, 5]", "low_ratings = [5]")
        study = app.api("POST", "/api/studies", text=other, status=201)
        before = len(app.api("GET", "/api/sessions"))
        reply = app.api(
            "POST",
            "/api/sessions",
            {"mode": "vr", "study_id": study["id"], "model": str(path)},
            status=422,
        )
        assert reply["detail"]["error"] == "model_unusable"
        assert (
            "question surprise: the model was trained with low ratings [4, 5]"
            in reply["detail"]["message"]
        )
        assert len(app.api("GET", "/api/sessions")) == before  # nothing was created
        sid, _ = app.session("vr", model=str(path))
        runner, process = app.hub.runner(sid), app.hub.predictions
        assert runner.prediction is not None and sid in process.sessions
        app.wait_for(lambda: process.pid is not None, what="the prediction process")
        app.api("POST", f"/api/sessions/{sid}/abort")
        # Completed once the process has made the session's last windows: it may still be
        # importing scikit-learn and reading the model (seconds on a busy machine), at most
        # CLOSE_TIMEOUT_S.
        app.wait_for(
            lambda: runner.recorder.closed, CLOSE_TIMEOUT_S + 5, what="the recording completed"
        )
        assert sid not in process.sessions
        without, _ = app.session("vr")
        assert app.hub.runner(without).prediction is None
