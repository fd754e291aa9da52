"""The ROS 2 adapter end to end: a real server, real DDS between processes, a short study.

Processes: the server; a kinematic base (tests/ros_nodes `base`); a minimal planner with a people
and a map publisher (`planner scene`); the adapter (`sean-together ros-adapter`); this test as the
participant's phone. Every ROS process keeps DDS on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST) in a domain of its own. The server runs at time scale 1, so its clock, the adapter's
event log and the ROS nodes' logs are all on the system clock.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import tomllib
from bisect import bisect_left
from statistics import median

import numpy as np
from mcap.reader import make_reader

from protocol.study import default_study_text
from tests.ros_helpers import ROOT, read_jsonl, ros_env, wait_for
from tests.timeouts import timeout
from tests.wsclient import Client, now_ns

NS = 1_000_000_000
ANSWER_DELAY_S = 0.4  # the participant's think time: each pause lasts about this long
GOAL_TOLERANCE_M = 0.4

TASKS = [((0.0, 0.0, 0.0), (3.5, 0.0)), ((3.5, 0.0, 1.5708), (3.5, 1.5))]


def short_study() -> str:
    """The default study's questions with short behaviours, a fixed cycle and two short tasks."""
    default = tomllib.loads(default_study_text())
    lines = [
        'name = "ros-adapter-short"',
        'first_behaviour = "nav_stack"',
        'advance = "auto"',
        "[behaviours.nav_stack]",
        "duration_s = 4.0",
        "[behaviours.spinning]",
        "duration_s = 2.4",
        "[behaviours.wrong_way]",
        "duration_s = 2.2",
        "[transitions]",
        'nav_stack = [{ to = "spinning", weight = 1.0 }]',
        'spinning = [{ to = "wrong_way", weight = 1.0 }]',
        'wrong_way = [{ to = "nav_stack", weight = 1.0 }]',
        "[pauses]",
        "before_s = 0.5",
        "after_s = 0.5",
        "[prompt]",
        "timeout_s = 0.0",
    ]
    for q in default["questions"]:
        lines += [
            "[[questions]]",
            f"id = {json.dumps(q['id'])}",
            f"text = {json.dumps(q['text'])}",
            f"anchors = {json.dumps(q['anchors'])}",
            f"low_ratings = {q['low_ratings']}",
        ]
    for i, ((sx, sy, syaw), (gx, gy)) in enumerate(TASKS):
        lines += [
            "[[tasks]]",
            f'name = "ros-{i + 1}"',
            f"start = {{ x = {sx}, y = {sy}, yaw = {syaw} }}",
            f"goal = {{ x = {gx}, y = {gy} }}",
            "max_duration_s = 40.0",
        ]
    return "\n".join(lines) + "\n"


PARAMS = f"""
[topics]
pose = "/odom"
pose_type = "odometry"
[goal]
tolerance_m = {GOAL_TOLERANCE_M}
[wrong_way]
distance_m = 1.5
[motion]
spin_angular = 0.9
[streams]
robot_pose_hz = 25.0
"""


async def answer_until_the_end(client: Client) -> int:
    answered = 0
    while True:
        message = await client.recv(60)
        if message["type"] == "prompt":
            await asyncio.sleep(ANSWER_DELAY_S)
            prompt = message["prompt"]
            await client.send(
                {
                    "type": "answer",
                    "prompt_id": prompt["id"],
                    "tapped_at": now_ns(),
                    "ratings": {q["id"]: 3 for q in prompt["questions"]},
                }
            )
            answered += 1
        elif message["type"] == "session_ended":
            return answered


def intervals(events: list[dict], start: str, end: str) -> list[tuple[int, int]]:
    """Wall-clock [start, end) pairs of the adapter's event log (e.g. pause to resume)."""
    out, opened = [], None
    for e in events:
        if e["event"] == start and opened is None:
            opened = e["arrived_ns"] if "arrived_ns" in e else e["wall_ns"]
        elif e["event"] == end and opened is not None:
            out.append((opened, e["arrived_ns"] if "arrived_ns" in e else e["wall_ns"]))
            opened = None
    return out


def behaviour_spans(events: list[dict]) -> list[tuple[str, int, int]]:
    """(behaviour, from, to) on the wall clock, to the next switch or the task's end."""
    spans, current = [], None
    for e in events:
        if e["event"] in ("behaviour", "task_ended", "session_ended"):
            if current is not None:
                spans.append((current[0], current[1], e["wall_ns"]))
            current = (e["behaviour"], e["wall_ns"]) if e["event"] == "behaviour" else None
    return spans


def active_parts(span: tuple[int, int], pauses: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The parts of a wall-clock span outside every pause."""
    parts, at = [], span[0]
    for p, r in pauses:
        if r <= at or p >= span[1]:
            continue
        if p > at:
            parts.append((at, p))
        at = max(at, r)
    if at < span[1]:
        parts.append((at, span[1]))
    return parts


def pose_at(odom: list[dict], times: list[int], t: int) -> dict:
    return odom[min(bisect_left(times, t), len(odom) - 1)]


async def test_a_short_study_runs_on_a_ros_base_through_the_adapter(server_factory, tmp_path):
    server = server_factory(time_scale=1.0)
    study_text = short_study()
    (tmp_path / "study.toml").write_text(study_text)
    (tmp_path / "params.toml").write_text(PARAMS)
    study = server.api("POST", "/api/studies", text_body=study_text)
    session = server.api(
        "POST",
        "/api/sessions",
        {"study_id": study["id"], "mode": "real", "participant_code": "ROS", "seed": 5},
    )
    sid = session["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    env = ros_env(tmp_path, 0)
    logs = {name: tmp_path / f"{name}.jsonl" for name in ("base", "stack", "adapter")}
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "tests.ros_nodes", "base", "--log", str(logs["base"])],
                env=env,
                cwd=ROOT,
            )
        )
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "tests.ros_nodes",
                    "planner",
                    "scene",
                    "--log",
                    str(logs["stack"]),
                ],
                env=env,
                cwd=ROOT,
            )
        )
        adapter = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server.cli",
                "ros-adapter",
                "--server",
                server.base_url,
                "--token",
                creds["robot_token"],
                "--params",
                str(tmp_path / "params.toml"),
                "--study",
                str(tmp_path / "study.toml"),
                "--event-log",
                str(logs["adapter"]),
                "--json",
            ],
            env=env,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=open(tmp_path / "adapter.err", "wb"),
        )
        procs.append(adapter)

        # Ready: the adapter synchronised its clock and DDS matched the base and the planner.
        def ready() -> bool:
            events = read_jsonl(logs["adapter"])
            matched = [e for e in events if e["event"] == "subscribers"]
            return (
                any(e["event"] == "clock" for e in events)
                and bool(matched)
                and matched[-1]["base"] >= 1
                and matched[-1]["goal"] >= 1
            )

        wait_for(ready, 30, "clock sync and the ROS nodes matched")
        phone = await Client.open(server.ws_url, role="phone", token=creds["phone_token"])
        server.api("POST", f"/api/sessions/{sid}/start")
        answered = await asyncio.wait_for(answer_until_the_end(phone), timeout(90))
        await phone.close()
        out, _ = await asyncio.to_thread(adapter.communicate, timeout=timeout(20))
        assert adapter.returncode == 0, (tmp_path / "adapter.err").read_text()[-3000:]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()

    result = json.loads(out.decode().strip().splitlines()[-1])
    final = server.api("GET", f"/api/sessions/{sid}")
    assert final["status"] == "ended" and final["ended_reason"] == "completed"
    assert result["session_ended"] == "completed" and result["faults"] == []
    assert result["errors_received"] == {}

    adapter_log, base_log, stack_log = (read_jsonl(logs[n]) for n in ("adapter", "base", "stack"))
    odom = [e for e in base_log if e["event"] == "odom"]
    odom_times = [e["wall_ns"] for e in odom]
    cmds = [e for e in base_log if e["event"] == "cmd"]
    lights = [e for e in base_log if e["event"] == "light"]
    pauses = intervals(adapter_log, "pause", "resume")
    assert len(pauses) == answered == result["pauses"] >= 6

    # Every pause, as the base saw it: a zero came, before the robot drove again, and no planner
    # command that reached the base was forwarded during the pause (the adapter's log below:
    # only zeros went out). Then the light: red after the pause, green after the resume. (How
    # fast the zero comes is bench/robot_pause.py's business, not a test's.)
    forwarded = {
        (e["linear"], e["angular"]): e["wall_ns"]
        for e in adapter_log
        if e["event"] == "cmd_vel" and e["linear"] != 0.0
    }
    planner_sent = {
        (e["linear"], e["angular"]): e["wall_ns"] for e in stack_log if e["event"] == "out"
    }
    assert len(planner_sent) == sum(1 for e in stack_log if e["event"] == "out")  # unique
    passed = [(c, planner_sent.get((c["linear"], c["angular"]))) for c in cmds]
    adapters_own = {(0.0, 0.0), (0.0, 0.9)}  # the hold and the spin (spin_angular)
    assert all(
        sent is not None for c, sent in passed if (c["linear"], c["angular"]) not in adapters_own
    ), "a command from nowhere"
    light_at = 0
    for p, r in pauses:
        # The pause's zero reached the base before the first planner command after the resume.
        zero_at = next(
            c["wall_ns"] for c in cmds if c["wall_ns"] >= p and c["linear"] == c["angular"] == 0
        )
        driving_at = next(
            (
                c["wall_ns"]
                for c, sent in passed
                if sent is not None and forwarded[(c["linear"], c["angular"])] >= r
            ),
            math.inf,
        )
        assert zero_at < driving_at
        assert not [
            c
            for c, sent in passed
            if sent is not None and p <= forwarded[(c["linear"], c["angular"])] < r
        ], (p, r)
        red = next(
            i
            for i in range(light_at, len(lights))
            if lights[i]["wall_ns"] >= p and lights[i]["r"] == 1.0
        )
        light_at = next(
            i
            for i in range(red, len(lights))
            if lights[i]["wall_ns"] >= r and lights[i]["g"] == 1.0
        )

    # The adapter's own log: from each pause's arrival to its resume, only zeros went out.
    for i, e in enumerate(adapter_log):
        if e["event"] == "pause":
            end = next(
                j
                for j in range(i, len(adapter_log))
                if adapter_log[j]["event"] in ("resume", "session_ended")
            )
            sent = [c for c in adapter_log[i:end] if c["event"] == "cmd_vel"]
            assert sent and all(c["linear"] == c["angular"] == 0 for c in sent)

    # Each behaviour, outside the pauses.
    spans = behaviour_spans(adapter_log)
    goals = [goal for _, goal in TASKS]
    task_of = {}
    for e in adapter_log:
        if e["event"] == "behaviour":
            task_of[e["wall_ns"]] = e["task_index"]
    seen = set()
    for name, t0, t1 in spans:
        gx, gy = goals[task_of[t0]]
        for a, b in active_parts((t0, t1), pauses):
            if b - a < 0.6 * NS:
                continue
            first, last = pose_at(odom, odom_times, a + NS // 10), pose_at(odom, odom_times, b)
            moved = math.hypot(last["x"] - first["x"], last["y"] - first["y"])
            d0 = math.hypot(gx - first["x"], gy - first["y"])
            d1 = math.hypot(gx - last["x"], gy - last["y"])
            if name == "spinning":
                turned = sum(
                    abs(math.remainder(o2["yaw"] - o1["yaw"], math.tau))
                    for o1, o2 in zip(
                        odom[bisect_left(odom_times, a + NS // 10) :],
                        odom[
                            bisect_left(odom_times, a + NS // 10) + 1 : bisect_left(odom_times, b)
                        ],
                    )
                )
                assert moved < 0.02 and turned > 0.3, (name, moved, turned)
            elif name == "nav_stack" and d0 > GOAL_TOLERANCE_M + 0.3 and b - a > NS:
                assert d1 < d0 - 0.2, (name, d0, d1)
            elif name == "wrong_way" and b - a > 1.5 * NS:
                assert d1 > d0 + 0.1, (name, d0, d1)
            seen.add(name)
    assert seen == {"nav_stack", "spinning", "wrong_way"}
    planner_goals = [e for e in stack_log if e["event"] == "goal"]
    assert {(g["x"], g["y"]) for g in planner_goals} >= {(3.5, 0.0), (3.5, 1.5)}
    assert all(g["frame"] == "map" for g in planner_goals)

    # The recording: the robot's pose at the base's odometry stamps (within the clock error),
    # the people, the map, the robot's status.
    with open(final["recording"], "rb") as handle:
        reader = make_reader(handle)
        by_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(
            topics=[
                "/world/robot_pose",
                "/world/pedestrians",
                "/world/map",
                "/world/goal",
                "/robot/status",
                "/protocol/effects",
            ]
        ):
            by_topic.setdefault(channel.topic, []).append(
                (message.publish_time, json.loads(message.data))
            )
    ended = [d for _, d in by_topic["/protocol/effects"] if d["kind"] == "task_ended"]
    assert [d["reason"] for d in ended] == ["goal_reached", "goal_reached"], ended

    def key(pose: dict) -> tuple:  # the yaw went through a quaternion: not bit for bit
        return pose["x"], pose["y"], round(pose["yaw"], 6)

    published: dict[tuple, list[dict]] = {}
    for e in odom:
        published.setdefault(key(e), []).append(e)
    errors = []
    for publish_time, data in by_topic["/world/robot_pose"]:
        sent = published.get(key(data))
        assert sent is not None, "a recorded pose the base never published"
        if len(sent) == 1:  # a pose the base held (a pause) has many stamps: which is moot
            errors.append(abs(publish_time - sent[0]["stamp"]))
    assert len(errors) > 100
    assert median(errors) < 5_000_000 and max(errors) < 30_000_000, (median(errors), max(errors))
    people = by_topic["/world/pedestrians"]
    assert len(people) > 50 and all(len(d["agents"]) == 2 for _, d in people)
    maps = by_topic["/world/map"]
    assert maps and maps[0][1]["width"] == 100 and maps[0][1]["height"] == 80
    assert maps[0][1]["data"].count(100) == sum(1 for v in maps[0][1]["data"] if v == 100) > 0
    assert [d for _, d in by_topic["/world/goal"]][:2] == [
        {"x": 3.5, "y": 0.0},
        {"x": 3.5, "y": 1.5},
    ]
    statuses = [d for _, d in by_topic["/robot/status"]]
    assert {s["light"] for s in statuses} == {"red", "green"}
    assert {s["behaviour"] for s in statuses} >= {"nav_stack", "spinning", "wrong_way"}

    # The export: people and map become features.
    dataset = tmp_path / "dataset"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "export",
            "--data-dir",
            str(server.data_dir),
            "--out",
            str(dataset),
            "--window-s",
            "2",
        ],
        check=True,
        cwd=ROOT,
        env=env,
        capture_output=True,
        timeout=timeout(60),
    )
    features = dataset / "features"
    assert np.load(features / "nearby_agents_mask.npy").any()
    assert np.load(features / "occupancy_mask.npy").any()
    assert np.load(features / "robot_pose_mask.npy").any()
