"""The wire protocol: every websocket message, one tagged union per direction.

Depends on pydantic alone. The JSON Schema (`sean-together protocol schema`, docs/wire-schema.json)
is generated from these models; docs/wire-protocol.md describes order and error codes for client
authors. Times are integer nanoseconds; a client's times are on its own clock (`t`, `tapped_at`),
the server's on the server's reference clock.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, model_validator

from protocol.features import FACIAL_FEATURES
from protocol.study import RATING_MAX, RATING_MIN

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 2 * 1024 * 1024  # larger messages get `message_too_large`; the socket lives on
MAX_FRAMES_PER_MESSAGE = 2000

# ------------------------------------------------------ strictness and ranges of client input
# What every number, flag and id a client sends must be (docs/wire-protocol.md, "Field ranges
# and strictness"). Numbers are strict: a JSON bool or string is never a number, a JSON float is
# never an integer (3.0 is refused where an integer is expected); a JSON integer is a fine float.
# Floats are finite: NaN, Infinity and overflowing literals (1e400) are refused.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
UINT32_MAX = 2**32 - 1
CLOCK_OFFSET_MAX = 2**62  # ns, about 146 years: a client clock may count from any epoch
CLOCK_RTT_MAX = 3_600 * 10**9  # ns: a probe slower than an hour measures nothing
MAX_TASK_INDEX = 65_535
MAX_STREAMS = 64  # streams a session's clients may announce in all (each is an MCAP channel)

Int64 = Annotated[int, Strict(), Field(ge=INT64_MIN, le=INT64_MAX)]
ClientTime = Annotated[
    int, Strict(), Field(ge=0, le=INT64_MAX, description="Client clock (ns), 0 to 2^63-1.")
]
Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Flag = Annotated[bool, Strict()]
# The wire's strict type check; the engine's check (protocol/engine.py) is the answer rule.
Rating = Annotated[int, Strict(), Field(ge=RATING_MIN, le=RATING_MAX)]
Count = Annotated[int, Strict(), Field(gt=0, le=100_000)]
Cell = Annotated[int, Strict(), Field(ge=-1, le=100)]
TaskIndex = Annotated[int, Strict(), Field(ge=0, le=MAX_TASK_INDEX)]
Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.:-]{1,64}$")]
StreamName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,47}$")]
QuestionId = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,63}$")]


class Role(StrEnum):
    WORLD = "world"  # SEAN via the Unity bridge, or the simulator
    ROBOT = "robot"  # a robot adapter (clients/ros_adapter): behaviours, pauses (docs/robot.md)
    PHONE = "phone"  # the pedestrian's survey page
    CONSOLE = "console"  # the experimenter's console


class ErrorCode(StrEnum):
    MALFORMED_JSON = "malformed_json"
    INVALID_MESSAGE = "invalid_message"
    UNKNOWN_TYPE = "unknown_type"
    HELLO_REQUIRED = "hello_required"
    UNSUPPORTED_VERSION = "unsupported_version"
    NOT_ALLOWED_FOR_ROLE = "not_allowed_for_role"
    MESSAGE_TOO_LARGE = "message_too_large"
    STREAM_NOT_ANNOUNCED = "stream_not_announced"
    STREAM_TAKEN = "stream_taken"
    INVALID_FRAME = "invalid_frame"
    RATING_OUT_OF_RANGE = "rating_out_of_range"
    BAD_RATINGS = "bad_ratings"
    PROMPT_NOT_OPEN = "prompt_not_open"
    STALE_TASK = "stale_task"
    NOT_ALLOWED_NOW = "not_allowed_now"
    SESSION_NOT_RUNNING = "session_not_running"
    INTERNAL = "internal"


# Websocket close codes (4000-4999 are the application's; docs/wire-protocol.md has the table).
CLOSE_SESSION_ENDED = 1000  # normal closure: the session ended
CLOSE_TOO_SLOW = 1008  # policy violation: the client fell too far behind reading its messages
CLOSE_INTERNAL = 1011  # an unexpected server fault on this one connection (it is logged)
CLOSE_UNSUPPORTED = 4400  # hello.version is not PROTOCOL_VERSION
CLOSE_UNAUTHENTICATED = 4401  # missing, malformed or forged token
CLOSE_FORBIDDEN = 4403  # a valid token that does not grant this role or session
CLOSE_HELLO_TIMEOUT = 4408  # no hello within the time limit
CLOSE_REPLACED = 4409  # another connection took this client's place
CLOSE_SILENT = 4410  # nothing received from the client for the client timeout (default 6 s)


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Pose(_Msg):
    x: Finite
    y: Finite
    yaw: Finite = 0.0


# ------------------------------------------------------------------------- sensor stream payloads


class StreamKind(StrEnum):
    ROBOT_POSE = "robot_pose"
    PARTICIPANT_POSE = "participant_pose"
    PEDESTRIANS = "pedestrians"
    GAZE = "gaze"
    FACE = "face"
    OCCUPANCY = "occupancy"
    GOAL = "goal"


class RobotPoseData(_Msg):
    """The robot's base in the map frame: metres, radians (counter-clockwise from +x)."""

    x: Finite
    y: Finite
    yaw: Finite


class ParticipantPoseData(_Msg):
    """The participant (the follower) in the map frame; `yaw` is the body's and `head_yaw` the
    head's heading, both in the map frame (radians CCW from +x), not relative to each other."""

    x: Finite
    y: Finite
    yaw: Finite
    head_yaw: Finite | None = None


class Agent(_Msg):
    id: str = Field(min_length=1, max_length=128)
    x: Finite
    y: Finite
    yaw: Finite


class PedestriansData(_Msg):
    """Every other pedestrian the world knows about, in the map frame."""

    agents: list[Agent] = Field(max_length=10_000)


class GazeData(_Msg):
    """The participant's combined gaze direction in the map frame (yaw) and its pitch, radians."""

    yaw: Finite
    pitch: Finite = 0.0
    valid: Flag = True


class FaceData(_Msg):
    """The 73 facial features in the order of protocol.features.FACIAL_FEATURES."""

    values: list[Finite] = Field(min_length=len(FACIAL_FEATURES), max_length=len(FACIAL_FEATURES))
    eye_valid: Flag = True
    lip_valid: Flag = True


class OccupancyData(_Msg):
    """An occupancy grid as in nav_msgs/OccupancyGrid: row-major from `origin`, cells 0 (free)
    to 100 (occupied), -1 unknown."""

    resolution: Finite = Field(gt=0, le=1000, description="Metres per cell.")
    width: Count
    height: Count
    origin: Pose
    data: list[Cell] = Field(description="width * height cells.")

    @model_validator(mode="after")
    def _size(self) -> OccupancyData:
        if len(self.data) != self.width * self.height:
            raise ValueError(
                f"data has {len(self.data)} cells; width * height is {self.width * self.height}"
            )
        return self


class GoalData(_Msg):
    """The current task's destination, map frame."""

    x: Finite
    y: Finite


STREAM_DATA: dict[StreamKind, type[_Msg]] = {
    StreamKind.ROBOT_POSE: RobotPoseData,
    StreamKind.PARTICIPANT_POSE: ParticipantPoseData,
    StreamKind.PEDESTRIANS: PedestriansData,
    StreamKind.GAZE: GazeData,
    StreamKind.FACE: FaceData,
    StreamKind.OCCUPANCY: OccupancyData,
    StreamKind.GOAL: GoalData,
}

# ---------------------------------------------------------------------------- client to server


class Hello(_Msg):
    type: Literal["hello"] = "hello"
    version: Int64 = Field(description="The protocol version the client speaks.")
    role: Role
    token: str = Field(max_length=4096)
    client: str = Field(
        default="", max_length=200, description="Client name and version, for logs."
    )


class StreamInfo(_Msg):
    name: StreamName
    kind: StreamKind
    rate_hz: Finite | None = Field(
        default=None, gt=0, le=100_000, description="Nominal rate, if any."
    )


class Announce(_Msg):
    """Declares the streams the world will send; frames of other streams are refused."""

    type: Literal["announce"] = "announce"
    streams: list[StreamInfo] = Field(min_length=1, max_length=MAX_STREAMS)


class Frame(_Msg):
    stream: StreamName
    seq: int = Field(
        strict=True,
        ge=0,
        le=UINT32_MAX,
        description="Per-stream sequence number, +1 per frame (MCAP's uint32).",
    )
    t: ClientTime = Field(description="Capture time on the client's clock (ns).")
    data: dict[str, Any] = Field(description="Checked against the stream kind's model.")


class Frames(_Msg):
    type: Literal["frames"] = "frames"
    frames: list[Frame] = Field(min_length=1, max_length=MAX_FRAMES_PER_MESSAGE)


class GoalReachedMsg(_Msg):
    type: Literal["goal_reached"] = "goal_reached"
    task_index: TaskIndex
    t: ClientTime


class AnswerMsg(_Msg):
    type: Literal["answer"] = "answer"
    prompt_id: Id
    ratings: dict[QuestionId, Rating] = Field(
        max_length=64, description="A rating 1-5 for every question of the prompt."
    )
    tapped_at: ClientTime = Field(description="When the participant submitted, client clock (ns).")


class Ping(_Msg):
    type: Literal["ping"] = "ping"
    id: Int64
    t0: Int64 = Field(description="Client clock when sent (ns).")


Distance = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]


class RobotStatusMsg(_Msg):
    """What the robot does now (docs/robot.md): at least every second, and at once on every
    change of light or behaviour. The server keeps the latest and records each on /robot/status."""

    type: Literal["robot_status"] = "robot_status"
    light: Literal["red", "green"] = Field(description="What the robot's light shows now.")
    behaviour: str | None = Field(
        max_length=64,
        description="The behaviour it executes now "
        "(the last `behaviour` message's), null before the first.",
    )
    paused: bool = Field(strict=True, description="True between a `pause` and its `resume`.")
    task_index: int = Field(
        strict=True, ge=-1, le=MAX_TASK_INDEX, description="The task it has; -1 before the first."
    )
    distance_to_start: Distance | None = Field(
        description="Metres from the task's start; null when unknown (no pose yet, no task)."
    )
    distance_to_goal: Distance | None = Field(
        description="Metres from the task's goal; null when unknown."
    )
    t: ClientTime


class ClockReport(_Msg):
    """The client's current estimate (protocol.clocksync):
    server_time = client_time + offset + drift_ppm * 1e-6 * (client_time - at)."""

    type: Literal["clock"] = "clock"
    offset: int = Field(strict=True, ge=-CLOCK_OFFSET_MAX, le=CLOCK_OFFSET_MAX)
    rtt: int = Field(strict=True, ge=0, le=CLOCK_RTT_MAX)
    drift_ppm: Finite = Field(default=0.0, ge=-1000, le=1000)
    at: ClientTime | None = Field(
        default=None,
        description="Client time at which `offset` holds (ns); without it drift is not applied.",
    )


ClientMessage = Annotated[
    Hello | Announce | Frames | GoalReachedMsg | AnswerMsg | Ping | ClockReport | RobotStatusMsg,
    Field(discriminator="type"),
]
CLIENT_MESSAGE: TypeAdapter[ClientMessage] = TypeAdapter(ClientMessage)

# Which client messages each role may send (after hello).
ALLOWED: dict[Role, frozenset[str]] = {
    Role.WORLD: frozenset({"announce", "frames", "goal_reached", "answer", "ping", "clock"}),
    Role.ROBOT: frozenset({"announce", "frames", "goal_reached", "robot_status", "ping", "clock"}),
    Role.PHONE: frozenset({"answer", "ping", "clock"}),
    Role.CONSOLE: frozenset({"ping"}),
}

# ---------------------------------------------------------------------------- server to client


class QuestionMsg(_Msg):
    id: str
    text: str
    anchors: list[str]


class PromptMsg(_Msg):
    """What a participant's client shows: never which behaviours the robot switched between."""

    id: str
    task_index: int
    phase: Literal["before", "after"]
    questions: list[QuestionMsg]
    opened_at: int


class NextPoint(_Msg):
    """Console only: the next scheduled point of the session, as the engine computes it."""

    kind: Literal["pause", "resume", "switch", "task_limit", "prompt_timeout"] = Field(
        description="pause: a prompt's pause begins; switch: the behaviour changes; task_limit: "
        "the task's time limit; prompt_timeout: the open prompt times out. (resume: reserved, "
        "never scheduled today: a prompt closes by an answer, a skip or its timeout.)"
    )
    at_active: int = Field(
        description="Session active time (ns) of the point; for "
        "prompt_timeout the frozen active time (the timeout is wall time)."
    )
    due: int = Field(
        description="Server time (ns) at which it falls if nothing else happens first."
    )
    task_index: int


CONTROLS = ("start", "pause", "resume", "skip", "next-task", "end", "abort")  # REST route names


class SessionState(_Msg):
    session_id: str
    mode: Literal["vr", "real"]
    phase: Literal["idle", "running", "prompting", "paused", "between_tasks", "ended"] = Field(
        description="The engine phase (docs/protocol.md)."
    )
    task_index: int
    task_count: int
    task_name: str | None = None
    behaviour: str | None = Field(default=None, description="Only for the world and console.")
    active: int = Field(description="Session active time (ns) at `at`.")
    at: int = Field(description="Server time of this state (ns).")
    prompt: PromptMsg | None = None
    prompts_answered: int = 0
    ended_reason: str | None = None
    next: NextPoint | None = Field(
        default=None,
        description="Console only: the next scheduled point, or null when nothing is scheduled.",
    )
    controls: list[str] = Field(
        default_factory=list,
        description="Console only: the "
        "experimenter controls (REST routes POST /api/sessions/{id}/<c>) "
        "the engine takes in this phase.",
    )


class Welcome(_Msg):
    type: Literal["welcome"] = "welcome"
    version: int = PROTOCOL_VERSION
    role: Role
    session_id: str
    participant_id: str | None = None
    participant_code: str | None = Field(
        default=None,
        description="The participant's code "
        "(e.g. P07), for the phone to show; with participant_id.",
    )
    time_scale: float = Field(description="Server clock speed: 1 in a study, >1 in demos/tests.")
    server_time: int
    state: SessionState


class StateMsg(_Msg):
    type: Literal["state"] = "state"
    state: SessionState


class TaskStartedMsg(_Msg):
    type: Literal["task_started"] = "task_started"
    task_index: int
    name: str
    start: Pose
    goal: Pose
    due: int | None = Field(
        default=None,
        description="Server time at which the task started "
        "(ns). Also sent to a world that connects mid-task, then with `t`.",
    )
    t: int | None = Field(
        default=None,
        description="Task active time now (ns), when sent to a "
        "world that connects mid-task; absent at the task's start.",
    )


class BehaviourMsg(_Msg):
    type: Literal["behaviour"] = "behaviour"
    task_index: int
    behaviour: str
    previous: str | None
    t: int = Field(description="Task active time of the switch (ns).")


class PauseMsg(_Msg):
    """Stop: freeze the simulation, or stop the robot and show the red light."""

    type: Literal["pause"] = "pause"
    reason: Literal["prompt", "experimenter"]
    prompt: PromptMsg | None = Field(default=None, description="Present when this client answers.")
    due: int


class PromptOpen(_Msg):
    type: Literal["prompt"] = "prompt"
    prompt: PromptMsg


class PromptClosedMsg(_Msg):
    type: Literal["prompt_closed"] = "prompt_closed"
    prompt_id: str
    outcome: Literal["answered", "skipped", "timed_out", "missed"]


class ResumeMsg(_Msg):
    type: Literal["resume"] = "resume"
    due: int | None = Field(
        default=None, description="Server time at which active time started again (ns)."
    )


class TaskEndedMsg(_Msg):
    type: Literal["task_ended"] = "task_ended"
    task_index: int
    reason: str


class SessionEndedMsg(_Msg):
    type: Literal["session_ended"] = "session_ended"
    reason: str


class AnswerAck(_Msg):
    type: Literal["answer_ack"] = "answer_ack"
    prompt_id: str
    duplicate: bool = Field(description="True when this answer had already been stored.")


class Pong(_Msg):
    type: Literal["pong"] = "pong"
    id: int
    t0: int
    t1: int = Field(description="Server clock when the ping arrived (ns).")
    t2: int = Field(description="Server clock when the pong left (ns).")


class ErrorMsg(_Msg):
    type: Literal["error"] = "error"
    code: ErrorCode
    message: str
    ref: str | None = Field(default=None, description="The `type` of the offending message.")


class LogMsg(_Msg):
    """Console only: one line of the session's timeline (an engine effect or a server event)."""

    type: Literal["log"] = "log"
    at: int
    kind: str
    data: dict[str, Any]


class StreamHealth(_Msg):
    """Live health of one stream (GET /api/sessions/{id}/streams, the console's snapshots)."""

    stream: str
    kind: StreamKind
    client: Role = Field(description="The role that announced the stream (and owns it).")
    count: int
    rate_hz: float = Field(description="Frames per second over the last 2 s (session time).")
    last_age_ms: float | None = Field(
        description="Since the last frame (session time), or null before the first."
    )
    silent: bool = Field(description="No frame for more than 1 s (session time).")
    gaps: int = Field(description="Jumps in `seq`.")
    missing: int = Field(description="Frames the jumps skipped.")
    latency_ms_median: float | None = Field(
        description="Receive time minus capture time "
        "mapped to the server clock, median of the last 512."
    )
    latency_ms_p99: float | None


class ClientInfo(_Msg):
    """One connected client and its clock."""

    role: Role
    client: str = Field(description="The name the client gave in its hello.")
    clock_synced: bool = Field(description="It has sent a `clock` report.")
    offset_ms: float
    rtt_ms: float | None
    drift_ppm: float
    last_heard_ms: float = Field(
        description="Real ms since the server last received anything "
        "from it (world, robot and phone are closed with 4410 past the "
        "client timeout)."
    )


class LivePrediction(_Msg):
    """The live model's prediction of one question from the window ending at `window_end`
    (docs/prediction.md)."""

    rating: int = Field(ge=RATING_MIN, le=RATING_MAX)
    p_low: float = Field(ge=0.0, le=1.0, description="Probability of a rating the study calls low.")
    low: bool = Field(description="Whether the predicted rating is a low one.")
    probabilities: dict[str, float] = Field(
        description=f"Rating '{RATING_MIN}'..'{RATING_MAX}' -> probability."
    )
    window_end: int = Field(description="The window's end, server clock (ns).")
    window_active: int = Field(description="The window's end, session active time (ns).")


class PromptMark(_Msg):
    """A prompt on the console's prediction strip: when it opened (session active time), what
    the model predicted from the window ending there, and the answer once given."""

    prompt_id: str
    active: int
    predicted: dict[str, LivePrediction] = Field(default_factory=dict)
    answers: dict[str, int] = Field(default_factory=dict)


class Predictions(_Msg):
    """Live prediction in a session created with a model: the latest per question, the prompts
    so far, and the session active time of every pause."""

    model: str = Field(description="The model file's name.")
    questions: list[str]
    latest: dict[str, LivePrediction] = Field(default_factory=dict)
    prompts: list[PromptMark] = Field(default_factory=list)
    pauses: list[int] = Field(
        default_factory=list, description="Session active time (ns) at each pause."
    )
    unavailable: str | None = Field(
        default=None,
        description="Set when the session's model is not predicting: it was rebuilt after a "
        "server restart and its model file is gone or changed (why, in words).",
    )


class WorldSnapshot(_Msg):
    """Console only, throttled: the latest value of each stream."""

    type: Literal["world"] = "world"
    at: int
    streams: dict[str, dict[str, Any]]
    health: list[StreamHealth] = Field(
        default_factory=list, description="Per stream: rate, age, gaps, latency."
    )
    clients: list[ClientInfo] = Field(
        default_factory=list, description="Connected clients and their clocks."
    )
    map_version: int = Field(
        default=0,
        description="Bumped when a new occupancy map arrives: "
        "fetch it from GET /api/sessions/{id}/map.",
    )
    robot: RobotStatusMsg | None = Field(
        default=None, description="The robot's latest `robot_status`, while a robot is connected."
    )
    predictions: Predictions | None = Field(
        default=None, description="Live prediction, in a session created with a model."
    )


ServerMessage = Annotated[
    (
        Welcome
        | StateMsg
        | TaskStartedMsg
        | BehaviourMsg
        | PauseMsg
        | PromptOpen
        | PromptClosedMsg
        | ResumeMsg
        | TaskEndedMsg
        | SessionEndedMsg
        | AnswerAck
        | Pong
        | ErrorMsg
        | LogMsg
        | WorldSnapshot
    ),
    Field(discriminator="type"),
]
SERVER_MESSAGE: TypeAdapter[ServerMessage] = TypeAdapter(ServerMessage)


def json_schema() -> dict[str, Any]:
    """The JSON Schema of both directions, for client authors (C#, JavaScript)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "sean-together wire protocol",
        "version": PROTOCOL_VERSION,
        "client_to_server": _type_required(CLIENT_MESSAGE.json_schema()),
        "server_to_client": _type_required(SERVER_MESSAGE.json_schema()),
        "stream_data": {
            kind.value: model.model_json_schema() for kind, model in STREAM_DATA.items()
        },
        "facial_features": list(FACIAL_FEATURES),
        "error_codes": [code.value for code in ErrorCode],
    }


def _type_required(schema: dict[str, Any]) -> dict[str, Any]:
    """`type` has a default in Python (so code can omit it) but is required on the wire."""
    for definition in schema.get("$defs", {}).values():
        if "const" in definition.get("properties", {}).get("type", {}):
            definition["required"] = ["type", *definition.get("required", [])]
    return schema
