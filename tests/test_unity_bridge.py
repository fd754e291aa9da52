"""The Unity bridge (clients/unity_bridge), for real: its C# core compiled with Mono's mcs and run
under mono, against a real sean-together server on loopback; its MonoBehaviours compiled against
stand-in UnityEngine (and SRanipal) types, so a mistake in them fails here too.

The live test gives the C# client's clock a deliberate offset and drift, streams at VR rates,
answers prompts, survives two server restarts (one while running, one with a prompt open) and
finishes both tasks; then the recording must hold its frames at their true capture times.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import queue
import re
import shutil
import statistics
import subprocess
import threading
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from protocol.features import FACIAL_FEATURES
from protocol.messages import (
    ALLOWED,
    CLIENT_MESSAGE,
    SERVER_MESSAGE,
    STREAM_DATA,
    AnswerAck,
    BehaviourMsg,
    ErrorCode,
    ErrorMsg,
    LogMsg,
    PauseMsg,
    Pong,
    Pose,
    PromptClosedMsg,
    PromptMsg,
    PromptOpen,
    QuestionMsg,
    ResumeMsg,
    Role,
    SessionEndedMsg,
    SessionState,
    StateMsg,
    StreamKind,
    TaskEndedMsg,
    TaskStartedMsg,
    Welcome,
    WorldSnapshot,
    json_schema,
)
from tests.studies import default_study_data, study_toml
from tests.timeouts import timeout

BRIDGE = Path(__file__).resolve().parent.parent / "clients" / "unity_bridge"
MCS, MONO = shutil.which("mcs"), shutil.which("mono")
pytestmark = pytest.mark.skipif(
    not (MCS and MONO), reason="needs Mono (mcs, mono): `make system-deps` installs them"
)

# The newest C# Debian's mcs takes; Unity's compiler takes more, so what builds here builds there.
LANGVERSION = "-langversion:7.2"
T = 1765600000123456789  # an epoch time in ns that a double cannot hold exactly
CLOCK_OFFSET_NS = 3_217_000_000  # LiveScenario.ClockOffsetNs: the C# clock runs this far ahead


def _sources(folder: str) -> list[str]:
    files = sorted(str(p) for p in (BRIDGE / folder).glob("*.cs"))
    assert files, f"no C# sources in {folder}"
    return files


def _mcs(out: Path, sources: list[str], *, target: str = "library", refs=(), defines=()) -> None:
    cmd = [
        MCS,
        LANGVERSION,
        f"-target:{target}",
        f"-out:{out}",
        "-warnaserror+",
        *(f"-r:{r}" for r in refs),
        *(f"-define:{d}" for d in defines),
        *sources,
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout(180))
    assert result.returncode == 0, f"mcs failed for {out.name}:\n{result.stdout}{result.stderr}"


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    """Every assembly of the package, built the way Unity splits them (one per asmdef)."""
    out = tmp_path_factory.mktemp("unity-bridge")
    core, unity_standins = out / "SeanTogether.Core.dll", out / "UnityStandIns.dll"
    unity, sranipal_standins = out / "SeanTogether.Unity.dll", out / "SRanipalStandIns.dll"
    # The core gets no UnityEngine at all: it must build against the .NET base library alone.
    _mcs(core, _sources("Runtime/Core"))
    _mcs(unity_standins, _sources("Tests/UnityStandIns"))
    _mcs(unity, _sources("Runtime/Unity"), refs=[core, unity_standins])
    _mcs(sranipal_standins, _sources("Tests/SRanipalStandIns"), refs=[unity_standins])
    _mcs(
        out / "SeanTogether.SRanipal.dll",
        _sources("Runtime/SRanipal"),
        refs=[core, unity, unity_standins, sranipal_standins],
        defines=["SEAN_TOGETHER_SRANIPAL"],
    )
    # Without the define (a project without the SDK) the streamer compiles to nothing.
    _mcs(
        out / "SeanTogether.SRanipal.NoSdk.dll",
        _sources("Runtime/SRanipal"),
        refs=[core, unity, unity_standins],
    )
    _mcs(
        out / "Samples.dll",
        sorted(str(p) for p in (BRIDGE / "Samples~").rglob("*.cs")),
        refs=[core, unity, unity_standins],
    )
    _mcs(out / "SeanTogether.Tests.exe", _sources("Tests/Runner"), target="exe", refs=[core])
    return out


def _run(build: Path, *args: str, seconds: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [MONO, "--debug", str(build / "SeanTogether.Tests.exe"), *args],
        cwd=build,
        capture_output=True,
        text=True,
        timeout=timeout(seconds),
    )


def _summary(output: str) -> tuple[int, int]:
    lines = [line for line in output.strip().splitlines() if line.strip()]
    match = re.fullmatch(r"(\d+) passed, (\d+) failed", lines[-1] if lines else "")
    assert match, f"no summary line at the end:\n{output[-3000:]}"
    return int(match[1]), int(match[2])


def test_every_assembly_compiles_and_the_package_is_laid_out_for_unity(build):
    package = json.loads((BRIDGE / "package.json").read_text())
    assert re.fullmatch(r"[a-z0-9.\-_]+", package["name"]) and package["unity"] >= "2020.3"
    for sample in package["samples"]:
        assert (BRIDGE / sample["path"]).is_dir(), sample["path"]
    asmdefs = {
        p.parent.relative_to(BRIDGE).as_posix(): json.loads(p.read_text())
        for p in BRIDGE.rglob("*.asmdef")
    }
    assert asmdefs["Runtime/Core"]["noEngineReferences"] is True  # Unity enforces the pure core
    assert asmdefs["Runtime/SRanipal"]["defineConstraints"] == ["SEAN_TOGETHER_SRANIPAL"]
    names = {a["name"] for a in asmdefs.values()}
    external = {"UnityEngine.UI", "ViveSR"}  # uGUI; the SRanipal SDK's asmdef (README)
    for folder, asmdef in asmdefs.items():
        assert set(asmdef["references"]) <= names | external, folder
    # The stand-ins must never compile inside Unity, next to the real UnityEngine.
    assert asmdefs["Tests"]["defineConstraints"] and not asmdefs["Tests"]["autoReferenced"]
    for source in (BRIDGE / "Runtime" / "Core").glob("*.cs"):
        assert "using UnityEngine" not in source.read_text(), source.name
    with_sdk = (build / "SeanTogether.SRanipal.dll").stat().st_size
    assert with_sdk > (build / "SeanTogether.SRanipal.NoSdk.dll").stat().st_size


def test_the_csharp_unit_tests_pass_under_mono(build):
    result = _run(build, "--unit", seconds=120)
    passed, failed = _summary(result.stdout)
    assert result.returncode == 0 and failed == 0 and passed >= 40, (
        result.stdout[-4000:] + result.stderr
    )


# ------------------------------------------------------------------------------- the contract


def _server_samples() -> list[str]:
    """One of every server message the world can receive, from the server's own models, with
    optional fields both set and left out; the exact text the server would send."""
    anchors = ["Incompetent", "Somewhat incompetent", "Neither", "Somewhat competent", "Competent"]
    prompt = PromptMsg(
        id="p0001",
        task_index=0,
        phase="before",
        opened_at=T,
        questions=[
            QuestionMsg(
                id="competence", text="How competent was the robot at navigating?", anchors=anchors
            ),
            QuestionMsg(id="surprise", text='Quotes " and \\ and ünïcødé', anchors=list("12345")),
        ],
    )
    state = SessionState(
        session_id="s-1",
        mode="vr",
        phase="prompting",
        task_index=0,
        task_count=4,
        task_name="task-1",
        behaviour="nav_stack",
        active=3_500_000_000,
        at=T,
        prompt=prompt,
        prompts_answered=2,
    )
    idle = SessionState(
        session_id="s-1", mode="real", phase="idle", task_index=-1, task_count=4, active=0, at=T
    )
    messages = [
        Welcome(role=Role.WORLD, session_id="s-1", time_scale=1.0, server_time=T, state=state),
        Welcome(
            role=Role.WORLD,
            session_id="s-1",
            participant_id="P01",
            time_scale=40.0,
            server_time=T,
            state=idle,
        ),
        StateMsg(state=state),
        TaskStartedMsg(
            task_index=0,
            name="task-1",
            start=Pose(x=2, y=2),
            goal=Pose(x=26.5, y=-16.25, yaw=1.5),
            due=T,
        ),
        TaskStartedMsg(
            task_index=1,
            name="task-2",
            start=Pose(x=26, y=16, yaw=3.14159),
            goal=Pose(x=4, y=17),
            t=1_500_000_000,
        ),
        BehaviourMsg(task_index=0, behaviour="nav_stack", previous=None, t=0),
        BehaviourMsg(task_index=0, behaviour="spinning", previous="nav_stack", t=40_000_000_000),
        PauseMsg(reason="prompt", prompt=prompt, due=T),
        PauseMsg(reason="experimenter", due=T + 1),
        PromptOpen(prompt=prompt),
        *(
            PromptClosedMsg(prompt_id="p0001", outcome=o)
            for o in ("answered", "skipped", "timed_out", "missed")
        ),
        ResumeMsg(due=T),
        ResumeMsg(),
        TaskEndedMsg(task_index=3, reason="time_limit"),
        SessionEndedMsg(reason="completed"),
        AnswerAck(prompt_id="p0001", duplicate=False),
        AnswerAck(prompt_id="p0001", duplicate=True),
        Pong(id=7, t0=T - 5, t1=T, t2=T + 3),
        *(
            ErrorMsg(code=code, message=f"{code.value} happened", ref="answer")
            for code in ErrorCode
        ),
        ErrorMsg(code=ErrorCode.MALFORMED_JSON, message="not JSON"),
        LogMsg(at=T, kind="pause", data={"nested": {"list": [1, 2.5, None, "x"]}}),
        WorldSnapshot(at=T, streams={"robot_pose": {"x": 1.0, "y": 2.0, "yaw": 0.5}}),
    ]
    covered = {m.type for m in messages}
    assert covered == set(json_schema()["server_to_client"]["discriminator"]["mapping"]), (
        "a server message type has no sample here (nor, perhaps, a C# class)"
    )
    return [m.model_dump_json() for m in messages]


def _invalid_server_samples() -> list[str]:
    """Messages the server's own models refuse; the C# client must refuse them too."""
    good = {
        "type": "task_started",
        "task_index": 0,
        "name": "t",
        "start": {"x": 0, "y": 0},
        "goal": {"x": 1, "y": 1},
    }
    cases = [
        {k: v for k, v in good.items() if k != "goal"},
        {**good, "task_index": 1.5},
        {**good, "start": {"y": 0}},
        {"type": "teleport"},
        {"type": "prompt_closed", "prompt_id": "p1", "outcome": "lost"},
        {"type": "answer_ack", "prompt_id": "p1"},
        {"type": "pause", "reason": "coffee", "due": 1},
        {"type": "pong", "id": 1, "t0": 1, "t1": 2},
        {"type": "behaviour", "task_index": 0, "behaviour": "x", "t": 0},
        {
            "type": "state",
            "state": {
                "session_id": "s",
                "mode": "ar",
                "phase": "idle",
                "task_index": 0,
                "task_count": 1,
                "active": 0,
                "at": 0,
            },
        },
        {
            "type": "prompt",
            "prompt": {
                "id": "p",
                "task_index": 0,
                "phase": "before",
                "opened_at": 1,
                "questions": [{"id": "q", "text": "t"}],
            },
        },
        ["type", "resume"],
    ]
    texts = [json.dumps(c) for c in cases] + ['{"type": "resume"', "resume"]
    for text in texts:
        with pytest.raises(ValueError):
            SERVER_MESSAGE.validate_json(text)
    return texts


def _same(decoded, original, path: str) -> None:
    if isinstance(original, dict):
        assert isinstance(decoded, dict), f"{path}: {decoded!r}"
        for key, value in original.items():
            assert key in decoded, f"{path}.{key}: the C# client does not read this field"
            _same(decoded[key], value, f"{path}.{key}")
    elif isinstance(original, list):
        assert isinstance(decoded, list) and len(decoded) == len(original), f"{path}: {decoded!r}"
        for k, (d, o) in enumerate(zip(decoded, original)):
            _same(d, o, f"{path}[{k}]")
    else:
        assert (
            decoded == original
            and type(decoded) is type(original)
            or (isinstance(original, float) and decoded == original)
        ), f"{path}: {decoded!r} != {original!r}"


def test_the_csharp_messages_match_the_servers_models(build, tmp_path):
    valid, invalid = _server_samples(), _invalid_server_samples()
    (tmp_path / "valid.jsonl").write_text("\n".join(valid) + "\n", encoding="utf-8")
    (tmp_path / "invalid.jsonl").write_text("\n".join(invalid) + "\n", encoding="utf-8")
    result = _run(build, "--contract", str(tmp_path), seconds=60)
    assert result.returncode == 0, result.stdout + result.stderr

    # Server to client: every field of every message, read by C# as the server meant it.
    decoded = [
        json.loads(line)
        for line in (tmp_path / "decoded.jsonl").read_text(encoding="utf-8").splitlines()
    ]
    assert len(decoded) == len(valid)
    for text, got in zip(valid, decoded):
        original = json.loads(text)
        assert "error" not in got, f"C# refused {text}: {got['error']}"
        kind = original.pop("type")
        if kind == "world":  # console-only; the world client keeps the raw snapshot
            original = {k: original[k] for k in ("at", "streams")}
        if kind in ("welcome", "state"):  # the schedule is the console's (null/[] for a world)
            original["state"] = {
                k: v for k, v in original["state"].items() if k not in ("next", "controls")
            }
        _same(got, original, kind)
    refused = [
        json.loads(line)
        for line in (tmp_path / "refused.jsonl").read_text(encoding="utf-8").splitlines()
    ]
    assert [r["refused"] for r in refused] == [True] * len(invalid), list(zip(invalid, refused))

    # Client to server: what C# sends, validated by the server's own models (extra fields
    # forbidden).
    lines = (tmp_path / "client.jsonl").read_text(encoding="utf-8").splitlines()
    messages = [CLIENT_MESSAGE.validate_json(line) for line in lines]
    # Every message a world may send (robot_status is the robot role's: docs/robot.md).
    world_types = set(json_schema()["client_to_server"]["discriminator"]["mapping"]) & (
        ALLOWED[Role.WORLD] | {"hello"}
    )
    assert {m.type for m in messages} == world_types
    by_type = {m.type: m for m in messages}
    assert by_type["hello"].version == 1 and by_type["hello"].role is Role.WORLD
    kinds = {s.name: s.kind for s in by_type["announce"].streams}
    assert set(kinds.values()) == set(StreamKind)
    for frame in by_type["frames"].frames:
        STREAM_DATA[kinds[frame.stream]].model_validate(frame.data)
        assert frame.t >= T
    assert {f.stream for f in by_type["frames"].frames} == set(kinds)
    face = next(f for f in by_type["frames"].frames if f.stream == "face").data
    assert len(face["values"]) == 73 and face["eye_valid"] is True and face["lip_valid"] is False
    names = (tmp_path / "facial_features.txt").read_text(encoding="utf-8").split()
    assert names == list(FACIAL_FEATURES), "the C# facial feature order differs from the server's"
    assert by_type["clock"].offset == -3_217_000_000 and by_type["clock"].at == T
    assert by_type["answer"].ratings == {"competence": 4, "surprise": 2, "intention": 5}
    assert by_type["answer"].tapped_at == T  # exact: integers never pass through a double


# ------------------------------------------------------------------------------ the live session


def _fast_two_task_study() -> str:
    """The default protocol, quicker (first prompt 3.5 s into a task) and with two tasks."""
    return study_toml(
        {"tasks": default_study_data()["tasks"][:2]},
        name="unity-bridge-test",
        behaviours={
            "nav_stack": {"duration_s": 4.0},
            "spinning": {"duration_s": 3.0},
            "wrong_way": {"duration_s": 3.0},
        },
        pauses={"before_s": 0.5, "after_s": 1.5},
    )


class _Transcript:
    """The C# program's stdout, line by line, with a wait that fails with the tail of it."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._queue.put(self.lines[-1])
        self._queue.put(None)

    def tail(self, n: int = 60) -> str:
        return "\n".join(self.lines[-n:])

    def wait_for(self, prefix: str, seconds: float) -> str:
        while True:
            try:
                line = self._queue.get(timeout=timeout(seconds))
            except queue.Empty:
                pytest.fail(f"no {prefix!r} from the C# client within {seconds} s:\n{self.tail()}")
            if line is None:
                pytest.fail(f"the C# client exited before {prefix!r}:\n{self.tail()}")
            if line.startswith(prefix):
                return line

    def finish(self, seconds: float) -> int:
        rc = self.proc.wait(timeout=timeout(seconds))
        self._thread.join(timeout(10))
        return rc


def _restart(server) -> None:
    """Stop the server and start it again on the same port and data folder: the session is
    rebuilt from its event log; the C# client has to find it again."""
    server.stop()
    server.start()


def _read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_the_csharp_client_runs_a_live_session_through_two_server_restarts(
    build, server_factory, tmp_path
):
    data, out = tmp_path / "data", tmp_path / "out"
    out.mkdir()
    # Real time: capture times are wall times.
    server = server_factory(time_scale=1.0, data_dir=data)
    study = server.api("POST", "/api/studies", text_body=_fast_two_task_study())["id"]
    sid = server.api(
        "POST",
        "/api/sessions",
        {"mode": "vr", "study_id": study, "seed": 4, "participant_code": "UNITY"},
    )["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")

    proc = subprocess.Popen(
        [
            MONO,
            "--debug",
            str(build / "SeanTogether.Tests.exe"),
            "--live",
            server.ws_url,
            creds["world_token"],
            sid,
            str(out),
        ],
        cwd=build,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    transcript = _Transcript(proc)
    try:
        transcript.wait_for("@ready", 30)
        server.api("POST", f"/api/sessions/{sid}/start")
        transcript.wait_for("@restart-me running", 40)  # the first prompt was answered
        _restart(server)
        phase = transcript.wait_for("@reconnected", 40).split("phase=")[1]
        assert phase in ("paused", "prompting"), transcript.tail()
        if phase == "paused":  # rebuilt and paused: the experimenter goes on
            server.api("POST", f"/api/sessions/{sid}/resume")
        transcript.wait_for("@restart-me prompting", 40)  # a prompt is open, unanswered
        _restart(server)
        transcript.wait_for("@reconnected phase=prompting", 40)
        rc = transcript.finish(90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # Kept with the test's tmp dir.
    (out / "transcript.txt").write_text("\n".join(transcript.lines) + "\n")
    passed, failed = _summary("\n".join(transcript.lines))
    assert rc == 0 and failed == 0, transcript.tail(120)

    session = server.api("GET", f"/api/sessions/{sid}")
    assert session["status"] == "ended" and session["ended_reason"] == "completed"

    # The answers: each prompt once, from the world, and the resent one recognised as a duplicate.
    prompts = server.api("GET", f"/api/sessions/{sid}/prompts")
    answered = [p for p in prompts if p["outcome"] == "answered"]
    assert len(answered) >= 2 and len({p["prompt_id"] for p in answered}) == len(answered)
    for p in answered:
        assert sorted(a["question_id"] for a in p["answers"]) == [
            "competence",
            "intention",
            "surprise",
        ]
        assert {a["role"] for a in p["answers"]} == {"world"}

    parts = sorted((data / "recordings").glob(f"{sid}*.mcap"))
    assert [p.name for p in parts] == [f"{sid}.1.mcap", f"{sid}.2.mcap", f"{sid}.mcap"]
    frames, answers, clocks = {}, [], []
    streams_per_part = []
    for part in parts:
        seen = set()
        with open(part, "rb") as handle:
            for _, channel, message in make_reader(handle).iter_messages():
                if channel.topic.startswith("/world/"):
                    stream = channel.topic.removeprefix("/world/")
                    key = (stream, message.sequence)
                    assert key not in frames, f"{key} recorded twice"
                    frames[key] = (message.publish_time, message.log_time)
                    seen.add(stream)
                elif channel.topic == "/protocol/answers":
                    answers.append(json.loads(message.data))
                elif channel.topic == "/clock/world":
                    clocks.append(json.loads(message.data))
        streams_per_part.append(seen)
    # Streaming went on after each restart.
    assert all({"robot_pose", "gaze", "face"} <= seen for seen in streams_per_part), (
        streams_per_part
    )

    captured = {
        (r["stream"], int(r["seq"])): (int(r["t_client"]), int(r["t_true"]))
        for r in _read_csv(out / "frames.csv")
    }
    assert set(frames) <= set(captured), "the recording has frames the client never captured"
    per_stream = Counter(stream for stream, _ in captured)
    recorded = Counter(stream for stream, _ in frames)
    assert set(recorded) == {kind.value for kind in StreamKind}, recorded
    for stream, n in per_stream.items():
        # Only frames in flight when the server went down may be missing.
        assert recorded[stream] >= 0.9 * n, (stream, recorded[stream], n)
    assert recorded["occupancy"] == recorded["goal"] == 2  # one of each per task
    assert 1.8 <= recorded["gaze"] / recorded["robot_pose"] <= 2.2  # 120 Hz against 60 Hz
    assert recorded["robot_pose"] >= 200, recorded  # about 7 s of active time at 60 Hz

    # Timestamps: every frame at its true capture time on the server's clock, although the client
    # clock was 3.217 s ahead and 40 ppm fast.
    raw = [captured[key][0] - captured[key][1] for key in frames]
    assert all(abs(r - CLOCK_OFFSET_NS) < 20_000_000 for r in raw)  # the skew really was there
    errors = [abs(publish - captured[key][1]) / 1e6 for key, (publish, _) in frames.items()]
    errors.sort()
    assert statistics.median(errors) < 1.0 and errors[-1] < 5.0, (
        f"mapping error ms: median {statistics.median(errors):.3f}, "
        f"p99 {errors[int(0.99 * (len(errors) - 1))]:.3f}, max {errors[-1]:.3f}"
    )
    assert all(log >= publish - 5_000_000 for publish, log in frames.values()), (
        "a frame arrived before its capture"
    )

    # Taps, mapped the same way; and the duplicate answer recorded as such, not stored again.
    taps = {r["prompt_id"]: int(r["t_true"]) for r in _read_csv(out / "taps.csv")}
    first = [a for a in answers if not a["duplicate"]]
    assert (
        sorted(a["prompt_id"] for a in first)
        == sorted(p["prompt_id"] for p in answered)
        == sorted(taps)
    )
    for a in first:
        assert abs(a["tapped_at_server"] - taps[a["prompt_id"]]) < 5_000_000, a
    assert any(a["duplicate"] and a["prompt_id"] == "p0001" for a in answers)
    # Its clock reports, on every connection.
    assert len(clocks) >= 6 and all(abs(c["offset"] + CLOCK_OFFSET_NS) < 20_000_000 for c in clocks)


QUIET_TIMEOUT_S = 3.5  # between the bridge's 2 s heartbeat and the 5 s of its clock bursts


def test_the_heartbeat_keeps_a_quiet_world_connected_and_5_s_would_not(build, server_factory):
    """A world that captures nothing (no frames) sends only its heartbeat and its clock bursts.
    Against a server that closes a silent world after 3.5 s, the default heartbeat keeps it on
    its first connection; a client sending only every 5 s (the clock bursts alone, as before the
    heartbeat) is closed with 4410, so this would fail with that interval."""
    server = server_factory(
        time_scale=1.0, extra_env={"SEAN_TOGETHER_CLIENT_TIMEOUT_S": str(QUIET_TIMEOUT_S)}
    )
    tokens = []
    for code in ("QUIET", "SLOW"):
        sid = server.api("POST", "/api/sessions", {"mode": "vr", "participant_code": code})["id"]
        tokens.append(server.api("GET", f"/api/sessions/{sid}/credentials")["world_token"])
    result = _run(build, "--quiet", server.ws_url, "7", *tokens, seconds=60)
    assert result.returncode == 0, result.stdout + result.stderr
    quiet = next(line for line in result.stdout.splitlines() if line.startswith("@quiet"))
    assert "default: connections=1 closes=[];" in quiet, quiet
    assert "4410" in quiet.split("every 5 s:")[1], quiet


def test_every_asset_of_the_package_has_its_meta_file_for_a_git_url_install():
    spec = importlib.util.spec_from_file_location("unity_meta", BRIDGE / "Tests" / "unity_meta.py")
    unity_meta = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(unity_meta)
    assert unity_meta.problems() == [], "run: python clients/unity_bridge/Tests/unity_meta.py"
    guids = [unity_meta.guid(p.relative_to(BRIDGE).as_posix()) for p in unity_meta.assets()]
    assert len(set(guids)) == len(guids) > 30
