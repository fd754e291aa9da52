"""Hostile client input for the fuzz tests: messages generated from the wire protocol's own JSON
Schema (docs/wire-schema.json, `protocol.messages.json_schema`), then mutated.

`sendings(...)` draws a `Sending`: what goes on the socket (text or binary frame) and what the
server must do with it, decided by the protocol's own parse function (the oracle): the `error`
code it must reply with, or None when the message is valid at the wire level (the session may
still refuse it with an error of its own), or `close` when the websocket layer must close.

Example counts: `SEAN_TOGETHER_FUZZ_EXAMPLES` (default: a few seconds' worth in `make test`;
`make fuzz` sets thousands).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Any

from hypothesis import strategies as st

from protocol.messages import MAX_MESSAGE_BYTES, json_schema
from protocol.wire import MAX_JSON_DEPTH, WireError, parse_client_message
from tests.jsonschema_strategy import from_schema

SCHEMA = json_schema()
EXAMPLES = int(os.environ.get("SEAN_TOGETHER_FUZZ_EXAMPLES", "30"))
MARK = 0.123456789  # a float no generator draws, replaced in the text by a non-finite literal

BOUNDARIES = [
    0,
    -1,
    1,
    5,
    6,
    2**31,
    2**32 - 1,
    2**32,
    2**53 + 1,
    2**62,
    2**62 + 1,
    2**63 - 1,
    2**63,
    -(2**63),
    -(2**63) - 1,
    2**64,
    2**80,
    1e308,
    -1e308,
    5e-324,
    -0.0,
    3.0,
    0.5,
    True,
    False,
    "3",
    None,
    86_400 * 10**9 + 1,
]
NON_FINITE = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"]


@dataclass
class Sending:
    data: str | bytes
    text: bool  # a text frame (data may still be bytes: invalid UTF-8 on purpose)
    mutation: str
    expect: str | None  # the error code the server must send, None if the message is valid
    close: int | None = None  # the close code the websocket layer must send instead

    def __repr__(self) -> str:
        shown = self.data[:300] if isinstance(self.data, (str, bytes)) else self.data
        return f"Sending({self.mutation}, text={self.text}, expect={self.expect}, {shown!r})"


def oracle(raw: str | bytes) -> str | None:
    try:
        parse_client_message(raw)
    except WireError as error:
        return error.code.value
    return None


def _leaves(value, path=()):
    """Every path into a JSON value (objects and arrays too, not only leaves)."""
    yield path, value
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _leaves(item, (*path, key))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            yield from _leaves(item, (*path, i))


def _set(message, path, value):
    if not path:
        return value
    target = message
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return message


def _realistic(message: dict, streams: dict[str, st.SearchStrategy], draw) -> dict:
    """Frames of announced streams, with data of their kind and a capture time of now, so that
    the fuzz gets past the checks that refuse everything random and reaches the recording."""
    if message.get("type") == "frames" and streams and draw(st.booleans()):
        for frame in message["frames"]:
            name = draw(st.sampled_from(sorted(streams)))
            frame.update(stream=name, t=time.time_ns(), data=draw(streams[name]))
    if message.get("type") in ("answer", "goal_reached", "clock") and draw(st.booleans()):
        key = {"answer": "tapped_at", "goal_reached": "t", "clock": "at"}[message["type"]]
        message[key] = time.time_ns()
        if message["type"] == "clock":
            message.update(offset=0, drift_ppm=0.0)
    return message


MUTATIONS = [
    "none",
    "none",
    "wrong_type",
    "drop",
    "extra",
    "boundary",
    "non_finite",
    "huge_string",
    "deep",
    "binary",
    "bad_utf8",
    "bad_utf8_text",
    "garbage",
    "type",
]


@st.composite
def sendings(draw, streams: dict[str, st.SearchStrategy] | None = None) -> Sending:
    """One hostile (or valid) thing to send. `streams`: announced stream name -> data strategy."""
    message: Any = draw(from_schema(SCHEMA["client_to_server"]))
    if streams and draw(st.integers(0, 2)) == 0:  # a third: frames the server should record
        message = {
            "type": "frames",
            "frames": [
                {"stream": "", "seq": draw(st.integers(0, 2**32 - 1)), "t": 0, "data": {}}
                for _ in range(draw(st.integers(1, 4)))
            ],
        }
        for frame in message["frames"]:
            name = draw(st.sampled_from(sorted(streams)))
            frame.update(stream=name, t=time.time_ns(), data=draw(streams[name]))
    else:
        message = _realistic(message, streams or {}, draw)
    mutation = draw(st.sampled_from(MUTATIONS))
    paths = list(_leaves(message))
    text: str | None = None
    if mutation == "wrong_type":
        path, _ = draw(st.sampled_from(paths))
        message = _set(
            message,
            path,
            draw(
                st.one_of(
                    st.text(max_size=8),
                    st.integers(),
                    st.floats(allow_nan=False),
                    st.booleans(),
                    st.none(),
                    st.lists(st.integers(), max_size=2),
                    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
                )
            ),
        )
    elif mutation == "drop":
        objects = [(p, v) for p, v in paths if isinstance(v, dict) and v]
        path, obj = draw(st.sampled_from(objects))
        del obj[draw(st.sampled_from(sorted(obj)))]
    elif mutation == "extra":
        objects = [(p, v) for p, v in paths if isinstance(v, dict)]
        _, obj = draw(st.sampled_from(objects))
        obj[draw(st.text(min_size=1, max_size=12))] = draw(st.integers() | st.text(max_size=5))
    elif mutation == "boundary":
        numbers = [p for p, v in paths if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if numbers:
            message = _set(
                message, draw(st.sampled_from(numbers)), draw(st.sampled_from(BOUNDARIES))
            )
    elif mutation == "non_finite":
        numbers = [p for p, v in paths if isinstance(v, (int, float)) and not isinstance(v, bool)]
        path = draw(st.sampled_from(numbers)) if numbers else ("type",)
        text = json.dumps(_set(message, path, MARK)).replace(
            repr(MARK), draw(st.sampled_from(NON_FINITE))
        )
    elif mutation == "huge_string":
        strings = [p for p, v in paths if isinstance(v, str)]
        size = draw(
            st.sampled_from(
                [5_000, 100_000, MAX_MESSAGE_BYTES - 200, MAX_MESSAGE_BYTES + 1, 3 * 1024 * 1024]
            )
        )
        message = _set(message, draw(st.sampled_from(strings)), "x" * size)
    elif mutation == "deep":
        path, _ = draw(st.sampled_from(paths))
        depth = draw(
            st.sampled_from(
                [MAX_JSON_DEPTH - 6, MAX_JSON_DEPTH, MAX_JSON_DEPTH + 1, 5_000, 300_000]
            )
        )
        text = json.dumps(_set(message, path, MARK)).replace(repr(MARK), "[" * depth + "]" * depth)
    elif mutation == "type":
        message["type"] = draw(
            st.one_of(
                st.integers(),
                st.none(),
                st.lists(st.text(max_size=3)),
                st.text(max_size=10),
                st.sampled_from(["HELLO", "", "frame"]),
            )
        )
    elif mutation == "garbage":
        text = draw(st.text(max_size=64))
    if mutation == "binary":
        data = json.dumps(message).encode()
        return Sending(data, False, mutation, oracle(data))
    if mutation == "bad_utf8":
        data = json.dumps(message).encode()[:40] + draw(
            st.sampled_from([b"\xff", b"\xc3\x28", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80"])
        )
        return Sending(data, False, mutation, oracle(data))
    if mutation == "bad_utf8_text":  # refused by the websocket layer itself
        return Sending(json.dumps(message).encode() + b"\xff", True, mutation, None, close=1007)
    raw = text if text is not None else json.dumps(message)
    return Sending(raw, True, mutation, oracle(raw))
