"""The one strict parse of what a client sends: raw websocket data in, a message or a `WireError`.

`parse_client_message` is the only way client input becomes a message. Whatever arrives, it either
returns a valid `ClientMessage` (every field in the range docs/wire-protocol.md states) or raises
`WireError` with the `error` reply's code, a short reason and the offending message's `type`; it
never raises anything else. Depends on pydantic alone, like the rest of `protocol`.

Limits checked here, before or while parsing:

* a binary frame is refused (the protocol is UTF-8 JSON text; a text frame with invalid UTF-8
  never gets here: the websocket layer closes it with 1007);
* more than `MAX_MESSAGE_BYTES` characters: `message_too_large`;
* JSON nested deeper than `MAX_JSON_DEPTH`: refused by pydantic-core's parser (jiter) while it
  parses, iteratively bounded, never a `RecursionError` (tests/test_wire_strict.py measures it);
* non-finite numbers, bools or strings for numbers, floats for integers, out-of-range integers:
  the field types of `protocol.messages`.

Times a client sends are on its own clock; where the server maps one to its clock (a frame's
`t`, an answer's `tapped_at`), `mapped_time_problem` bounds the result to within
`MAX_CLOCK_DISTANCE_NS` of the server's clock, so nothing outside what storage holds is stored.
"""

from __future__ import annotations

from pydantic import ValidationError
from pydantic_core import from_json

from protocol.errors import ProtocolError
from protocol.messages import (
    CLIENT_MESSAGE,
    MAX_MESSAGE_BYTES,
    ClientMessage,
    ErrorCode,
    ErrorMsg,
)
from protocol.study import RATING_MAX, RATING_MIN

MAX_JSON_DEPTH = 201  # pydantic-core's (jiter's) nesting limit, measured; a message needs 6
MAX_CLOCK_DISTANCE_NS = 24 * 3600 * 10**9  # a mapped client time within a day of the server's
MAX_REASON = 300  # characters of an error reply's message
MAX_REF = 64  # characters of an echoed `type`


class WireError(ProtocolError):
    """A client message that is refused: becomes an `error` reply; the socket lives on."""

    def __init__(self, code: ErrorCode, message: str, ref: str | None = None):
        self.code = code
        self.message = _clip(message, MAX_REASON)
        self.ref = ref
        super().__init__(self.message)

    def reply(self) -> ErrorMsg:
        return ErrorMsg(code=self.code, message=self.message, ref=self.ref)


def parse_client_message(raw: str | bytes) -> ClientMessage:
    """The message in one websocket text frame, or `WireError`. `bytes` is a binary frame."""
    if not isinstance(raw, str):
        raise WireError(
            ErrorCode.MALFORMED_JSON,
            "binary frames are not accepted: send each message as JSON in a UTF-8 text frame",
        )
    if len(raw) > MAX_MESSAGE_BYTES:
        raise WireError(
            ErrorCode.MESSAGE_TOO_LARGE, f"{len(raw)} characters; the limit is {MAX_MESSAGE_BYTES}"
        )
    try:
        return CLIENT_MESSAGE.validate_json(raw)
    except ValidationError as exc:
        kind = _type_of(raw)
        code, reason = _classify(exc, kind)
        raise WireError(code, reason, _ref(kind)) from None


def mapped_time_problem(field: str, server_time: int, now: int) -> str | None:
    """Why a client time that the connection's clock estimate maps to `server_time` is refused
    (more than `MAX_CLOCK_DISTANCE_NS` from the server clock's `now`), or None."""
    distance = server_time - now
    if abs(distance) <= MAX_CLOCK_DISTANCE_NS:
        return None
    return (
        f"{field} maps to {distance / 1e9:+.0f} s from the server clock; the limit is "
        f"{MAX_CLOCK_DISTANCE_NS // 10**9} s (is the clock report right?)"
    )


def _classify(exc: ValidationError, kind: object) -> tuple[ErrorCode, str]:
    errors = exc.errors(include_url=False, include_input=False)
    err = errors[0]
    problem = err["type"]
    if problem == "json_invalid":
        if "recursion limit" in err["msg"]:
            return ErrorCode.MALFORMED_JSON, f"JSON nested deeper than {MAX_JSON_DEPTH} levels"
        return ErrorCode.MALFORMED_JSON, f"the message is not valid JSON ({err['msg']})"
    if problem == "union_tag_invalid":
        if isinstance(kind, str):
            return ErrorCode.UNKNOWN_TYPE, f"unknown message type {_clip(kind, MAX_REF)!r}"
        return ErrorCode.INVALID_MESSAGE, "'type' must be a string naming a message type"
    if problem in ("union_tag_not_found", "model_attributes_type", "model_type"):
        return ErrorCode.INVALID_MESSAGE, "a message is a JSON object with a string 'type'"
    if kind == "frames" and any(
        e["type"] == "too_long" and tuple(e["loc"][1:]) == ("frames",) for e in errors
    ):
        return ErrorCode.MESSAGE_TOO_LARGE, err["msg"]
    loc = err["loc"][1:]  # without the union tag
    if kind == "answer" and loc[:1] == ("ratings",) and len(loc) == 2:
        return (
            ErrorCode.RATING_OUT_OF_RANGE,
            f"ratings.{_clip(str(loc[1]), 64)}: a rating is an integer {RATING_MIN}-{RATING_MAX}",
        )
    where = ".".join(_clip(str(p), 64) for p in loc)
    return ErrorCode.INVALID_MESSAGE, f"{where}: {err['msg']}" if where else err["msg"]


def _type_of(raw: str) -> object:
    """The `type` of a refused message, whatever it is (None if it is not a JSON object)."""
    try:
        value = from_json(raw)
    except ValueError:  # not JSON, or nested past the parser's limit: no recursion here either
        return None
    return value.get("type") if isinstance(value, dict) else None


def _ref(kind: object) -> str | None:
    """The reply's `ref`: a short string only, never a number, a list or a megabyte of text."""
    return kind if isinstance(kind, str) and len(kind) <= MAX_REF else None


def _clip(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."
