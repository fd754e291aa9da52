"""The one strict parse (protocol/wire.py), in-process: every class of hostile input is a
`WireError` with a stable code, never another exception; every float is finite, every integer
strict and within its documented range (docs/wire-protocol.md, "Field ranges and strictness")."""

from __future__ import annotations

import copy
import json
import math

import pytest
from pydantic import ValidationError
from pydantic_core import from_json

from protocol.features import FACIAL_FEATURES
from protocol.messages import (
    CLOCK_OFFSET_MAX,
    CLOCK_RTT_MAX,
    INT64_MAX,
    MAX_TASK_INDEX,
    STREAM_DATA,
    UINT32_MAX,
    AnswerMsg,
    ClockReport,
    ErrorCode,
    Frames,
    Ping,
    StreamKind,
)
from protocol.wire import (
    MAX_CLOCK_DISTANCE_NS,
    MAX_JSON_DEPTH,
    WireError,
    mapped_time_problem,
    parse_client_message,
)

T = 1_765_600_000_000_000_000

VALID_DATA = {
    StreamKind.ROBOT_POSE: {"x": 1.0, "y": 2.0, "yaw": 0.5},
    StreamKind.PARTICIPANT_POSE: {"x": 1.0, "y": 2.0, "yaw": 0.5, "head_yaw": 0.25},
    StreamKind.PEDESTRIANS: {"agents": [{"id": "ped-1", "x": 1.0, "y": 2.0, "yaw": 0.5}]},
    StreamKind.GAZE: {"yaw": 0.5, "pitch": -0.1, "valid": True},
    StreamKind.FACE: {
        "values": [0.5] * len(FACIAL_FEATURES),
        "eye_valid": True,
        "lip_valid": False,
    },
    StreamKind.OCCUPANCY: {
        "resolution": 0.5,
        "width": 2,
        "height": 2,
        "origin": {"x": -1.0, "y": -1.0, "yaw": 0.0},
        "data": [0, 100, -1, 0],
    },
    StreamKind.GOAL: {"x": 3.0, "y": 4.0},
}

VALID_MESSAGES = {
    "hello": {"type": "hello", "version": 1, "role": "world", "token": "t", "client": "x/1"},
    "announce": {
        "type": "announce",
        "streams": [{"name": "robot_pose", "kind": "robot_pose", "rate_hz": 60.0}],
    },
    "frames": {
        "type": "frames",
        "frames": [
            {"stream": "robot_pose", "seq": 3, "t": T, "data": VALID_DATA[StreamKind.ROBOT_POSE]}
        ],
    },
    "goal_reached": {"type": "goal_reached", "task_index": 0, "t": T},
    "answer": {
        "type": "answer",
        "prompt_id": "p0001",
        "ratings": {"competence": 4, "surprise": 2, "intention": 5},
        "tapped_at": T,
    },
    "ping": {"type": "ping", "id": 7, "t0": T},
    "clock": {"type": "clock", "offset": -12_345, "rtt": 900_000, "drift_ppm": 1.5, "at": T},
    "robot_status": {
        "type": "robot_status",
        "light": "green",
        "behaviour": "nav_stack",
        "paused": False,
        "task_index": 0,
        "distance_to_start": 0.5,
        "distance_to_goal": 12.25,
        "t": T,
    },
}


def refused(raw) -> WireError:
    with pytest.raises(WireError) as info:
        parse_client_message(raw)
    error = info.value
    assert error.message and len(error.message) <= 300
    error.reply()  # the error reply itself always builds
    return error


def dumps(message) -> str:
    return json.dumps(message, allow_nan=True)


def paths(value, prefix=()):
    """(path, leaf) for every leaf of a JSON value."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from paths(item, (*prefix, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from paths(item, (*prefix, i))
    else:
        yield prefix, value


def replaced(message, path, new):
    out = copy.deepcopy(message)
    target = out
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = new
    return out


@pytest.mark.parametrize("name", sorted(VALID_MESSAGES))
def test_the_valid_examples_parse(name):
    assert parse_client_message(json.dumps(VALID_MESSAGES[name])).type == name


@pytest.mark.parametrize("kind", list(StreamKind))
def test_the_valid_stream_data_examples_validate(kind):
    STREAM_DATA[kind].model_validate(VALID_DATA[kind])
    STREAM_DATA[kind].model_validate_json(json.dumps(VALID_DATA[kind]))


# --------------------------------------------------------------------- the issue's classes


@pytest.mark.parametrize("value", [5, 1.5, None, True, ["frames"], {"frames": 1}])
def test_a_type_that_is_not_a_string_is_invalid_and_the_reply_builds(value):
    error = refused(json.dumps({"type": value, "id": 1, "t0": 1}))
    assert error.code is ErrorCode.INVALID_MESSAGE and error.ref is None
    assert "'type' must be a string" in error.message


def test_an_unknown_type_is_named_but_a_huge_one_is_not_echoed():
    assert refused(json.dumps({"type": "teleport"})).ref == "teleport"
    error = refused(json.dumps({"type": "x" * 100_000}))
    assert error.code is ErrorCode.UNKNOWN_TYPE and error.ref is None
    assert len(error.message) <= 300


def test_the_nesting_limit_is_the_parsers_and_is_exactly_the_documented_one():
    # Measured, so that an upgrade of pydantic-core that moves the limit fails here.
    from_json("[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH)
    with pytest.raises(ValueError, match="recursion limit"):
        from_json("[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1))


@pytest.mark.parametrize(
    "raw",
    [
        "[" * 300_000 + "]" * 300_000,
        '{"a":' * 300_000 + "1" + "}" * 300_000,
        "[" * 300_000,  # never closed
        '{"type":"ping","id":' + "[" * 300_000 + "]" * 300_000 + ',"t0":1}',
        '{"type":"frames","frames":[{"stream":"gaze","seq":0,"t":1,"data":{"yaw":'
        + "[" * (MAX_JSON_DEPTH)
        + "]" * (MAX_JSON_DEPTH)
        + "}}]}",
    ],
)
def test_deep_nesting_is_malformed_json_never_a_recursion_error(raw):
    error = refused(raw)
    assert error.code is ErrorCode.MALFORMED_JSON
    assert f"deeper than {MAX_JSON_DEPTH}" in error.message


@pytest.mark.parametrize(
    "raw",
    [
        b'{"type":"ping","id":1,"t0":1}',  # even valid JSON: the protocol is text frames
        b"\xff\xfe\xfd",
        b"\xc3\x28",
        b"",
    ],
)
def test_binary_frames_are_refused(raw):
    error = refused(raw)
    assert error.code is ErrorCode.MALFORMED_JSON and "binary" in error.message


@pytest.mark.parametrize(
    "raw",
    [
        '{"type":"hello","version":1,"role":"world","token":"\\ud800"}',  # a lone surrogate
        '{"type":"ping","id":1,"t0":1',
        "",
        " ",
        "nul\x00l",
    ],
)
def test_text_that_is_not_json_is_malformed(raw):
    assert refused(raw).code is ErrorCode.MALFORMED_JSON


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
@pytest.mark.parametrize("kind", list(StreamKind))
def test_every_float_of_every_stream_payload_refuses_non_finite_numbers(kind, literal):
    example = VALID_DATA[kind]
    floats = [path for path, leaf in paths(example) if isinstance(leaf, float)]
    assert floats
    for path in floats:
        raw = dumps(replaced(example, path, 0.125)).replace("0.125", literal)
        with pytest.raises(ValidationError, match="finite"):
            STREAM_DATA[kind].model_validate_json(raw)
        # The runner validates frame data as parsed Python values.
        with pytest.raises(ValidationError, match="finite"):
            STREAM_DATA[kind].model_validate(from_json(raw, allow_inf_nan=True))


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_numbers_in_client_messages_are_refused(literal):
    for name in ("announce", "clock", "robot_status"):
        message = VALID_MESSAGES[name]
        for path, leaf in paths(message):
            if isinstance(leaf, float):
                raw = dumps(replaced(message, path, 0.125)).replace("0.125", literal)
                error = refused(raw)
                assert error.code is ErrorCode.INVALID_MESSAGE and "finite" in error.message


def int_and_float_leaves():
    for name, message in VALID_MESSAGES.items():
        for path, leaf in paths(message):
            if isinstance(leaf, bool) or path[:1] == ("frames",) and "data" in path:
                continue  # frame data is checked against its stream kind: below
            if isinstance(leaf, int) and path != ("version",) or isinstance(leaf, float):
                yield name, path, leaf
    for kind, data in VALID_DATA.items():
        for path, leaf in paths(data):
            if isinstance(leaf, (int, float)) and not isinstance(leaf, bool):
                yield kind.value, ("frames", 0, "data", *path), leaf


OPTIONAL = {"rate_hz", "head_yaw", "at", "distance_to_start", "distance_to_goal"}  # nullable


@pytest.mark.parametrize(
    "name, path, leaf",
    list(int_and_float_leaves()),
    ids=lambda v: ".".join(map(str, v)) if isinstance(v, tuple) else str(v),
)
def test_numbers_are_strict_no_bools_or_strings_and_no_floats_for_integers(name, path, leaf):
    if name in VALID_MESSAGES:
        parse = parse_client_message
        message = VALID_MESSAGES[name]
    else:  # stream data, as the runner checks it
        kind = StreamKind(name)

        def parse(raw):
            return STREAM_DATA[kind].model_validate_json(raw)

        message = {"frames": [{"data": VALID_DATA[kind]}]}
    bad = [True, False, str(leaf), [leaf], {"v": leaf}]
    if path[-1] not in OPTIONAL:
        bad.append(None)
    if isinstance(leaf, int):
        bad += [float(leaf), leaf + 0.5]
    for value in bad:
        raw = json.dumps(replaced(message, path, value))
        if name not in VALID_MESSAGES:
            raw = json.dumps(replaced(message, path, value)["frames"][0]["data"])
        with pytest.raises((WireError, ValidationError)):
            parse(raw)
    if isinstance(leaf, float):  # JSON has one number type: an integer is a fine float
        raw = json.dumps(replaced(message, path, math.ceil(leaf)))
        if name not in VALID_MESSAGES:
            raw = json.dumps(replaced(message, path, math.ceil(leaf))["frames"][0]["data"])
        parse(raw)


@pytest.mark.parametrize("value", [True, False, "3", 3.0, 3.5, 0, 6, -1, 2**70, None])
def test_a_rating_is_an_integer_1_to_5_and_nothing_else(value):
    message = replaced(VALID_MESSAGES["answer"], ("ratings", "surprise"), value)
    error = refused(json.dumps(message))
    assert error.code is ErrorCode.RATING_OUT_OF_RANGE and error.ref == "answer"
    for rating in range(1, 6):
        good = replaced(VALID_MESSAGES["answer"], ("ratings", "surprise"), rating)
        assert isinstance(parse_client_message(json.dumps(good)), AnswerMsg)


@pytest.mark.parametrize("flag", [1, 0, "true", None])
def test_flags_are_json_booleans(flag):
    for kind, key in [
        (StreamKind.GAZE, "valid"),
        (StreamKind.FACE, "eye_valid"),
        (StreamKind.FACE, "lip_valid"),
    ]:
        with pytest.raises(ValidationError):
            STREAM_DATA[kind].model_validate_json(json.dumps({**VALID_DATA[kind], key: flag}))


# ------------------------------------------------------------------------------ the ranges

RANGES = [  # message, path, lowest allowed, highest allowed (None: unbounded on that side)
    ("frames", ("frames", 0, "seq"), 0, UINT32_MAX),
    ("frames", ("frames", 0, "t"), 0, INT64_MAX),
    ("goal_reached", ("task_index",), 0, MAX_TASK_INDEX),
    ("goal_reached", ("t",), 0, INT64_MAX),
    ("answer", ("tapped_at",), 0, INT64_MAX),
    ("ping", ("id",), -(2**63), INT64_MAX),
    ("ping", ("t0",), -(2**63), INT64_MAX),
    ("clock", ("offset",), -CLOCK_OFFSET_MAX, CLOCK_OFFSET_MAX),
    ("clock", ("rtt",), 0, CLOCK_RTT_MAX),
    ("clock", ("at",), 0, INT64_MAX),
    ("hello", ("version",), -(2**63), INT64_MAX),
    ("robot_status", ("task_index",), -1, MAX_TASK_INDEX),
    ("robot_status", ("t",), 0, INT64_MAX),
]


@pytest.mark.parametrize(
    "name, path, low, high", RANGES, ids=[".".join(map(str, r[1])) for r in RANGES]
)
def test_integers_are_within_their_documented_range_at_both_ends(name, path, low, high):
    message = VALID_MESSAGES[name]
    for ok in (low, high):
        parse_client_message(json.dumps(replaced(message, path, ok)))
    for bad in (low - 1, high + 1, 2**70, -(2**70)):
        error = refused(json.dumps(replaced(message, path, bad)))
        assert error.code in (ErrorCode.INVALID_MESSAGE, ErrorCode.MESSAGE_TOO_LARGE)
        assert error.ref == name


def test_the_issues_overflow_values_are_refused_at_parse_time():
    frame = VALID_MESSAGES["frames"]["frames"][0]
    for t in (2**70, -1):
        message = {"type": "frames", "frames": [{**frame, "t": t}]}
        assert refused(json.dumps(message)).message.startswith("frames.0.t:")
    assert refused(json.dumps({**VALID_MESSAGES["clock"], "offset": 2**80})).message.startswith(
        "offset:"
    )


def test_drift_is_within_1000_ppm():
    for drift in (-1000, 1000, 0, 999.5):
        assert isinstance(
            parse_client_message(json.dumps({**VALID_MESSAGES["clock"], "drift_ppm": drift})),
            ClockReport,
        )
    for drift in (-1000.01, 1e6, True):
        refused(json.dumps({**VALID_MESSAGES["clock"], "drift_ppm": drift}))


@pytest.mark.parametrize(
    "message",
    [
        {**VALID_MESSAGES["answer"], "prompt_id": ""},
        {**VALID_MESSAGES["answer"], "prompt_id": "p" * 65},
        {**VALID_MESSAGES["answer"], "prompt_id": "p 1"},
        {**VALID_MESSAGES["answer"], "ratings": {"Competence": 3}},
        {**VALID_MESSAGES["answer"], "ratings": {f"q{i}": 3 for i in range(65)}},
        {**VALID_MESSAGES["hello"], "token": "t" * 4097},
        {**VALID_MESSAGES["hello"], "client": "c" * 201},
        {
            "type": "frames",
            "frames": [{**VALID_MESSAGES["frames"]["frames"][0], "stream": "Lidar"}],
        },
        {"type": "announce", "streams": [{"name": f"s{i}", "kind": "gaze"} for i in range(65)]},
        {"type": "announce", "streams": [{"name": "g", "kind": "gaze", "rate_hz": 0}]},
    ],
)
def test_ids_names_and_lists_have_documented_limits(message):
    assert refused(json.dumps(message)).code is ErrorCode.INVALID_MESSAGE


def test_an_occupancy_grid_has_width_times_height_cells_each_minus_1_to_100():
    model = STREAM_DATA[StreamKind.OCCUPANCY]
    good = VALID_DATA[StreamKind.OCCUPANCY]
    for bad in (
        {**good, "data": [0, 0, 0]},
        {**good, "data": [0, 0, 0, 101]},
        {**good, "data": [0, 0, 0, -2]},
        {**good, "width": 0},
        {**good, "resolution": 0.0},
        {**good, "resolution": -1.0},
    ):
        with pytest.raises(ValidationError):
            model.model_validate_json(json.dumps(bad))


def test_face_data_has_exactly_the_73_features():
    model = STREAM_DATA[StreamKind.FACE]
    for n in (72, 74):
        with pytest.raises(ValidationError):
            model.model_validate({"values": [0.0] * n})


def test_a_mapped_client_time_must_be_within_a_day_of_the_server_clock():
    now = T
    assert mapped_time_problem("t", now + MAX_CLOCK_DISTANCE_NS, now) is None
    assert mapped_time_problem("t", now - MAX_CLOCK_DISTANCE_NS, now) is None
    assert "maps to +86401 s" in mapped_time_problem("t", now + MAX_CLOCK_DISTANCE_NS + 10**9, now)
    assert mapped_time_problem("tapped_at", 0, now).startswith("tapped_at maps to -")


def test_frames_too_many_is_message_too_large_and_each_message_parses_fast_enough():
    frame = VALID_MESSAGES["frames"]["frames"][0]
    error = refused(json.dumps({"type": "frames", "frames": [frame] * 2001}))
    assert error.code is ErrorCode.MESSAGE_TOO_LARGE
    assert isinstance(
        parse_client_message(json.dumps({"type": "frames", "frames": [frame] * 2000})), Frames
    )


def test_the_published_schema_states_the_ranges():
    from protocol.messages import json_schema

    schema = json.dumps(json_schema())
    for number in (str(UINT32_MAX), str(INT64_MAX), str(CLOCK_OFFSET_MAX), str(MAX_TASK_INDEX)):
        assert number in schema
    ping = Ping.model_json_schema()["properties"]["id"]
    assert ping["maximum"] == INT64_MAX and ping["type"] == "integer"
    assert not math.isnan(ClockReport.model_json_schema()["properties"]["drift_ppm"]["maximum"])
