"""The wire protocol's published JSON Schema, and parsing from raw JSON text."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from protocol.features import FACIAL_FEATURES
from protocol.messages import CLIENT_MESSAGE, SERVER_MESSAGE, AnswerMsg, Frames, Hello

DOCS = Path(__file__).resolve().parent.parent / "docs" / "wire-schema.json"


def test_the_schema_in_docs_is_the_one_the_code_generates():
    printed = subprocess.run(
        [sys.executable, "-m", "server.cli", "protocol", "schema"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    assert json.loads(printed) == json.loads(DOCS.read_text()), (
        "docs/wire-schema.json is stale: sean-together protocol schema > docs/wire-schema.json"
    )


def test_the_schema_lists_every_message_type_and_the_facial_features():
    schema = json.loads(DOCS.read_text())
    client = set(schema["client_to_server"]["discriminator"]["mapping"])
    server = set(schema["server_to_client"]["discriminator"]["mapping"])
    assert client == {
        "hello",
        "announce",
        "frames",
        "goal_reached",
        "answer",
        "ping",
        "clock",
        "robot_status",
    }
    assert {"welcome", "pause", "resume", "prompt", "answer_ack", "error"} <= server
    assert schema["facial_features"] == list(FACIAL_FEATURES) and len(FACIAL_FEATURES) == 73


def test_client_messages_parse_from_raw_json_text():
    hello = CLIENT_MESSAGE.validate_json(
        '{"type":"hello","version":1,"role":"phone","token":"t","client":"x"}'
    )
    assert isinstance(hello, Hello) and hello.role == "phone"
    answer = CLIENT_MESSAGE.validate_json(
        '{"type":"answer","prompt_id":"p0001","ratings":{"competence":5},"tapped_at":17}'
    )
    assert isinstance(answer, AnswerMsg) and answer.ratings == {"competence": 5}
    frames = CLIENT_MESSAGE.validate_json(
        '{"type":"frames","frames":[{"stream":"gaze","seq":3,"t":9,"data":{"yaw":0.5}}]}'
    )
    assert isinstance(frames, Frames) and frames.frames[0].data == {"yaw": 0.5}


@pytest.mark.parametrize(
    "raw",
    [
        '{"type":"answer","prompt_id":"p1","ratings":{"competence":"five"},"tapped_at":1}',
        '{"type":"hello","version":1,"role":"admin","token":"t"}',
        '{"type":"frames","frames":[]}',
        '{"type":"ping","id":1,"t0":1,"extra":true}',
    ],
)
def test_invalid_client_messages_are_refused(raw):
    with pytest.raises(ValidationError):
        CLIENT_MESSAGE.validate_json(raw)


def test_server_messages_round_trip_through_json():
    raw = (
        '{"type":"pause","reason":"prompt","due":5,"prompt":{"id":"p0001","task_index":0,'
        '"phase":"before","opened_at":6,"questions":[{"id":"competence","text":"?",'
        '"anchors":["a","b","c","d","e"]}]}}'
    )
    message = SERVER_MESSAGE.validate_json(raw)
    assert json.loads(message.model_dump_json()) == json.loads(raw)
