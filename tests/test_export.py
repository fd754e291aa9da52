"""Export to the SEAN TOGETHER format: window arithmetic on hand-built recordings with known
trajectories, damaged and missing data, and simulated sessions from a real server."""

from __future__ import annotations

import asyncio
import fcntl
import hashlib
import json
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from protocol.engine import (
    BehaviourSet,
    Paused,
    Prompt,
    PromptClosed,
    Resumed,
    SessionEnded,
    TaskEnded,
    TaskStarted,
)
from protocol.features import EYE_FEATURES, FACIAL_FEATURES
from protocol.messages import StreamKind
from protocol.study import Pose2D, default_study_text
from storage.dataset import load_dataset
from storage.db import AnswerRow, Database, ParticipantRow, PromptRow, SessionRow
from storage.export import ExportError, ExportOptions, export_dataset
from storage.recorder import Recorder
from tests.servers import LiveServer
from tests.sessions import run_session
from tests.studies import default_study_data, study_toml

NS = 1_000_000_000
W0 = 1_800_000_000 * NS  # wall time of the session start in the hand-built recordings
RATE = 60  # Hz, the hand-built streams' rate
N_EYE = len(EYE_FEATURES)

# ----------------------------------------------------------------------- hand-built sessions

Frame = Callable[[float], dict | None]  # active seconds -> payload, or None for no frame


@dataclass
class Pause:
    active_s: float
    wall_s: float  # how long the pause lasted
    phase: str = "before"
    ratings: dict = field(default_factory=lambda: {"competence": 1, "surprise": 5, "intention": 3})
    outcome: str = "answered"


def _wall(active_s: float, pauses: list[Pause]) -> int:
    """Wall ns of an active time: an active time at a pause is the moment it began."""
    return (
        W0
        + round(active_s * NS)
        + sum(round(p.wall_s * NS) for p in pauses if p.active_s < active_s)
    )


def build_session(
    data_dir: Path,
    *,
    pauses: list[Pause],
    end_s: float,
    streams: dict[str, Frame],
    sid: str = "se_hand",
    code: str = "P1",
    participant_id: str | None = None,
    in_pause: dict[str, Frame] | None = None,
    state: dict[str, dict] | None = None,
    raw: list[tuple[str, float, dict]] = (),
    split_at_s: float | None = None,
) -> list[Path]:
    """One session: a database row per prompt and answer, and a recording in the server's
    channel layout (storage.recorder) with the engine's effects and the given frames.

    `streams` give frames at RATE over active time; `in_pause` frames during the pauses (as a
    real-world session, where the world goes on); `state` one message each at the start
    (occupancy, goal); `raw` extra messages written as they are (damaged ones); `split_at_s`
    starts a second part there, as a server restart does. `participant_id`: the participant
    (made with `code` unless it exists: a second session of that person); default pa_<code>."""
    (data_dir / "recordings").mkdir(parents=True, exist_ok=True)
    study_text = default_study_text()
    db = Database(f"sqlite:///{data_dir / 'sean-together.db'}")
    db.add_study(
        study_id="default",
        name="default",
        toml=study_text,
        sha256=hashlib.sha256(study_text.encode()).hexdigest(),
    )
    pid = participant_id or f"pa_{code}"
    participant = db.get_participant(participant_id=pid) or ParticipantRow(id=pid, code=code)
    db.create_session(
        session=SessionRow(
            id=sid,
            study_id="default",
            study_toml=study_text,
            seed=0,
            mode="vr",
            time_scale=1.0,
            participant_id=participant.id,
            status="ended",
        ),
        participant=participant,
    )

    messages: list[tuple[int, int, str, dict]] = []  # (log, pub, topic or stream, data)
    for kind, fn in streams.items():
        for k in range(int(end_s * RATE) + 1):
            t = k / RATE
            data = fn(t)
            if data is not None:
                pub = _wall(t, pauses)
                messages.append((pub + 20_000_000, pub, kind, data))
    for kind, data in (state or {}).items():
        messages.append((W0, W0, kind, data))
    for kind, t, data in raw:
        pub = _wall(t, pauses)
        messages.append((pub + 20_000_000, pub, "!" + kind, data))

    effects = [
        TaskStarted(
            due=W0,
            active=0,
            task_index=0,
            name="task-1",
            start=Pose2D(x=0, y=0),
            goal=Pose2D(x=50, y=5),
        ),
        BehaviourSet(
            due=W0, active=0, t=0, task_index=0, segment=0, behaviour="nav_stack", previous=None
        ),
    ]
    rows, answers = [], []
    for i, p in enumerate(pauses):
        start = _wall(p.active_s, pauses)
        end = start + round(p.wall_s * NS)
        a = round(p.active_s * NS)
        prompt = Prompt(
            id=f"p{i + 1:04d}",
            task_index=0,
            phase=p.phase,
            from_behaviour="nav_stack",
            to_behaviour="spinning",
            switch_at=a + 4 * NS,
            t=a,
            active=a,
            due=start,
            opened_at=start,
            questions=("competence", "surprise", "intention"),
        )
        answered = p.outcome == "answered"
        effects += [
            Paused(due=start, active=a, prompt=prompt),
            PromptClosed(
                due=end,
                active=a,
                prompt_id=prompt.id,
                outcome=p.outcome,
                ratings=p.ratings if answered else None,
            ),
            Resumed(due=end, active=a),
        ]
        if in_pause:
            for k in range(1, int(p.wall_s * RATE)):
                for kind, fn in in_pause.items():
                    pub = start + round(k / RATE * NS)
                    messages.append((pub + 20_000_000, pub, kind, fn(p.active_s)))
        rows.append(
            PromptRow(
                session_id=sid,
                prompt_id=prompt.id,
                task_index=0,
                phase=p.phase,
                from_behaviour="nav_stack",
                to_behaviour="spinning",
                switch_at_ns=a + 4 * NS,
                t_ns=a,
                active_ns=a,
                due_ns=start,
                opened_at_ns=start,
                closed_at_ns=end,
                outcome=p.outcome,
            )
        )
        answers += [
            AnswerRow(
                session_id=sid,
                prompt_id=prompt.id,
                question_id=q,
                rating=r,
                tapped_at_client_ns=end,
                tapped_at_ns=end,
                received_at_ns=end,
                active_ns=a,
                role="world",
            )
            for q, r in p.ratings.items()
            if answered
        ]
    end_wall, end_a = _wall(end_s, pauses), round(end_s * NS)
    effects += [
        TaskEnded(due=end_wall, active=end_a, task_index=0, reason="goal_reached", t=end_a),
        SessionEnded(due=end_wall, active=end_a, reason="completed"),
    ]
    for e in effects:
        messages.append((e.due, e.due, "/protocol/effects", e.model_dump(mode="json")))
    with db.session() as s:
        s.add_all(rows + answers)
        s.commit()
    db.close()

    messages.sort(key=lambda m: (m[0], m[1], m[2]))
    split = _wall(split_at_s, pauses) if split_at_s is not None else None
    batches = (
        [messages]
        if split is None
        else [[m for m in messages if m[0] < split], [m for m in messages if m[0] >= split]]
    )
    paths = []
    kinds = {k.value: k for k in StreamKind}
    names = sorted({m[2].lstrip("!") for m in messages if not m[2].startswith("/")})
    for number, batch in enumerate(batches):
        path = data_dir / "recordings" / (f"{sid}.mcap" if number == 0 else f"{sid}.{number}.mcap")
        # Small chunks, as the live recorder's frequent flushes make them.
        with Recorder(path, metadata={"session_id": sid}, chunk_size=16 * 1024) as rec:
            seq: dict[str, int] = {}
            for name in names:
                rec.add_stream(name, kinds[name])
            for log, pub, name, data in batch:
                if name.startswith("/"):
                    rec.write(name, log_time=log, publish_time=pub, message=data)
                elif name.startswith("!"):  # as it is: no derived Foxglove message
                    rec.write(f"/world/{name[1:]}", log_time=log, publish_time=pub, message=data)
                else:
                    rec.write_frame(
                        name, seq=seq.setdefault(name, 0), log_time=log, publish_time=pub, data=data
                    )
                    seq[name] += 1
        paths.append(path)
    return paths


def export(data_dir: Path, out: Path, **options):
    warnings: list[str] = []
    report = export_dataset(
        data_dir, out, ExportOptions(**options), progress=False, warn=warnings.append
    )
    return load_dataset(out), report, warnings


def steps_before(prompt_s: float, n: int = 40, rate: float = 5.0) -> np.ndarray:
    return prompt_s - (n - 1 - np.arange(n)) / rate


FACE = np.linspace(0.0, 1.0, len(FACIAL_FEATURES))


def face(t: float, *, eye: bool = True) -> dict:
    return {"values": FACE.tolist(), "eye_valid": eye, "lip_valid": True}


def empty_map(width: int = 300, height: int = 200, cells: tuple = ()) -> dict:
    data = np.zeros((height, width), int)
    for row, col in cells:
        data[row, col] = 100
    return {
        "resolution": 0.1,
        "width": width,
        "height": height,
        "origin": {"x": 0.0, "y": 0.0, "yaw": 0.0},
        "data": data.ravel().tolist(),
    }


def moving_world(speed: float = 0.5) -> dict[str, Frame]:
    """The robot drives along +x; the participant follows 1.5 m behind and 0.3 m to the left."""

    def x(t):
        return 1.0 + speed * t

    return {
        "robot_pose": lambda t: {"x": x(t), "y": 2.0, "yaw": 0.0},
        "participant_pose": lambda t: {"x": x(t) - 1.5, "y": 2.3, "yaw": 0.0, "head_yaw": 0.0},
        "pedestrians": lambda t: {
            "agents": [
                {"id": "near", "x": x(t) + 3.0, "y": 1.0, "yaw": math.pi},
                {"id": "far", "x": x(t) + 10.0, "y": 2.0, "yaw": 0.0},
            ]
        },
        "gaze": lambda t: {"yaw": 0.3, "pitch": -0.1, "valid": True},
        "face": face,
    }


STATE = {"occupancy": empty_map(), "goal": {"x": 50.0, "y": 5.0}}

# ------------------------------------------------------------------------------ window tests


def test_a_participant_at_a_fixed_offset_gives_constant_features(tmp_path):
    build_session(
        tmp_path / "data",
        pauses=[Pause(20.0, 3.0, phase="after")],
        end_s=22.0,
        streams=moving_world(),
        state=STATE,
    )
    ds, report, warnings = export(tmp_path / "data", tmp_path / "out")
    assert warnings == [] and report.samples == len(ds) == 1
    f = ds.features
    for mask in (
        "robot_pose_mask",
        "participant_pose_mask",
        "goal_mask",
        "gaze_direction_mask",
        "occupancy_mask",
        "facial_mask",
    ):
        assert f[mask].all(), mask
    np.testing.assert_allclose(
        f["participant_pose"][0], np.tile([-1.5, 0.3, 1.0, 0.0], (40, 1)), atol=1e-5
    )
    t = steps_before(20.0)
    np.testing.assert_allclose(f["robot_pose"][0, :, 0], 1.0 + 0.5 * t, atol=1e-5)
    # The goal is fixed in the map, so in the robot frame it comes nearer as the robot drives.
    np.testing.assert_allclose(
        f["goal"][0], np.stack([49.0 - 0.5 * t, np.full(40, 3.0)], 1), atol=1e-4
    )
    assert (f["nearby_agents_count"][0] == 1).all()  # "far" is beyond 7.2 m
    np.testing.assert_allclose(
        f["nearby_agents_pose"][0, :, 0], np.tile([3.0, -1.0, -1.0, 0.0], (40, 1)), atol=1e-5
    )
    assert f["nearby_agents_mask"][0, :, 0].all() and not f["nearby_agents_mask"][0, :, 1:].any()
    assert np.isnan(f["nearby_agents_pose"][0, :, 1:]).all()  # padding is masked, not zero
    gaze = [math.cos(-0.1) * math.cos(0.3), math.cos(-0.1) * math.sin(0.3), math.sin(-0.1)]
    np.testing.assert_allclose(f["gaze_direction"][0], np.tile(gaze, (40, 1)), atol=1e-5)
    np.testing.assert_allclose(f["facial"][0], np.tile(FACE, (40, 1)), atol=1e-6)

    # Labels by the study's rules (competence 1-2 low, surprise 4-5 low), and the metadata.
    assert ds.question_ids == ["competence", "surprise", "intention"]
    assert ds.labels["ratings"][0].tolist() == [1, 5, 3]
    assert ds.labels["low"][0].tolist() == [1, 1, 0]
    m = {k: v[0].item() for k, v in ds.meta.items()}
    assert m["sample_id"] == "se_hand/p0001" and m["participant_code"] == "P1"
    assert (m["phase"], m["behaviour_before"], m["behaviour_after"]) == (
        "after",
        "nav_stack",
        "spinning",
    )
    assert (m["mode"], m["task_index"], m["outcome"]) == ("vr", 0, "answered")
    assert m["session_time_s"] == pytest.approx(20.0) and m["active_time_s"] == pytest.approx(20)
    manifest = ds.manifest
    assert manifest["features"]["facial"]["names"] == list(FACIAL_FEATURES)
    assert manifest["features"]["participant_pose"]["names"] == [
        "participant_pose_x",
        "participant_pose_y",
        "participant_pose_cos_theta",
        "participant_pose_sin_theta",
    ]
    assert manifest["sources"][0]["path"] == "recordings/se_hand.mcap"
    assert (
        manifest["sources"][0]["sha256"]
        == hashlib.sha256((tmp_path / "data/recordings/se_hand.mcap").read_bytes()).hexdigest()
    )


def rotated_world() -> tuple[dict[str, Frame], dict]:
    """The robot stands at (2, 3) facing +y (yaw 90 degrees)."""
    streams = {
        "robot_pose": lambda t: {"x": 2.0, "y": 3.0, "yaw": math.pi / 2},
        "participant_pose": lambda t: {"x": 2.0, "y": 5.0, "yaw": math.pi},
        "pedestrians": lambda t: {
            "agents": [
                {"id": "left", "x": 1.0, "y": 3.0, "yaw": 0.0},
                {"id": "behind", "x": 2.0, "y": 1.0, "yaw": math.pi / 2},
            ]
        },
        "gaze": lambda t: {"yaw": math.pi, "pitch": 0.0, "valid": True},
        "face": face,
    }
    # One occupied cell, [1.0, 1.1) x [3.0, 3.1): 1 m to the robot's left, 0.05 m ahead.
    state = {"occupancy": empty_map(100, 100, cells=[(30, 10)]), "goal": {"x": 2.0, "y": 10.0}}
    return streams, state


def test_a_rotated_robot_gives_the_right_frame_transform(tmp_path):
    streams, state = rotated_world()
    build_session(
        tmp_path / "data", pauses=[Pause(10.0, 2.0)], end_s=11.0, streams=streams, state=state
    )
    ds, _, warnings = export(tmp_path / "data", tmp_path / "out")
    assert warnings == []
    f = ds.features
    # Robot frame: x forward (map +y), y left (map -x).
    np.testing.assert_allclose(
        f["participant_pose"][0], np.tile([2.0, 0.0, 0.0, 1.0], (40, 1)), atol=1e-6
    )
    np.testing.assert_allclose(f["goal"][0], np.tile([7.0, 0.0], (40, 1)), atol=1e-6)
    np.testing.assert_allclose(
        f["nearby_agents_pose"][0, :, 0], np.tile([0.0, 1.0, 0.0, -1.0], (40, 1)), atol=1e-6
    )
    np.testing.assert_allclose(
        f["nearby_agents_pose"][0, :, 1], np.tile([-2.0, 0.0, 1.0, 0.0], (40, 1)), atol=1e-6
    )
    np.testing.assert_allclose(f["gaze_direction"][0], np.tile([0.0, 1.0, 0.0], (40, 1)), atol=1e-6)
    # The occupied cell lands on one pixel: row 35 (0.05 m ahead), column 26 (0.95 m left).
    occupancy = f["occupancy"][0]
    assert occupancy.shape == (40, 72, 72)
    assert (occupancy[:, 35, 26] == 100).all() and ((occupancy == 100).sum(axis=(1, 2)) == 1).all()
    # Off the map (map x < 0: more than 2 m to the left; map y < 0: 3 m behind) is unknown.
    assert (occupancy[:, :, :16] == -1).all() and (occupancy[:, 66:, :] == -1).all()
    assert np.isin(occupancy[:, :66, 16:], [0, 100]).all()

    # The paper's real-world comparison: 120 degrees forward and backward, at most 5 people.
    ds, _, _ = export(tmp_path / "data", tmp_path / "fov", fov_deg=120, max_people=5)
    assert (ds.features["nearby_agents_count"][0] == 1).all()  # "left" is outside the view
    np.testing.assert_allclose(
        ds.features["nearby_agents_pose"][0, :, 0, :2], np.tile([-2.0, 0.0], (40, 1)), atol=1e-6
    )
    assert ds.features["nearby_agents_pose"].shape == (1, 40, 5, 4)
    ds, _, _ = export(tmp_path / "data", tmp_path / "one", max_people=1)
    assert (ds.features["nearby_agents_count"][0] == 2).all()  # counted before the cut
    np.testing.assert_allclose(
        ds.features["nearby_agents_pose"][0, :, 0, :2], np.tile([0.0, 1.0], (40, 1)), atol=1e-6
    )  # the nearest


def test_a_pause_inside_the_window_is_excluded(tmp_path):
    # The robot drives at 1 m/s, so its x is the active time. During the pauses the world goes
    # on (as in a real-world session) and the participant wanders 5 m off: that must not show.
    def robot(t):
        return {"x": t, "y": 2.0, "yaw": 0.0}

    def participant(t):
        return {"x": t - 1.5, "y": 2.0, "yaw": 0.0}

    pauses = [Pause(5.0, 1.0), Pause(15.0, 5.0), Pause(20.0, 3.0)]
    build_session(
        tmp_path / "data",
        pauses=pauses,
        end_s=21.0,
        streams={"robot_pose": robot, "participant_pose": participant},
        in_pause={
            "robot_pose": robot,
            "participant_pose": lambda t: {"x": t + 5.0, "y": 2.0, "yaw": 0.0},
        },
    )
    ds, _, warnings = export(tmp_path / "data", tmp_path / "out")
    assert len(ds) == 3
    f = ds.features
    # p0003: 8 s of active time, 12.2 .. 20.0, across the 5 s pause at 15.
    t = steps_before(20.0)
    assert f["robot_pose_mask"][2].all() and f["participant_pose_mask"][2].all()
    np.testing.assert_allclose(f["robot_pose"][2, :, 0], t, atol=1e-5)
    np.testing.assert_allclose(f["participant_pose"][2, :, 0], -1.5, atol=1e-5)
    expected_wall = [_wall(a, pauses) for a in t]
    assert f["step_wall_ns"][2].tolist() == expected_wall
    assert f["step_wall_ns"][2, 15] - f["step_wall_ns"][2, 14] == 5 * NS + NS // 5  # 15.0 -> 15.2
    # p0001 opened 5 s into the session: its first 14 steps are before the start.
    assert not f["robot_pose_mask"][0, :14].any() and f["robot_pose_mask"][0, 14:].all()
    assert (f["step_wall_ns"][0, :14] == -1).all() and f["step_wall_ns"][0, 14] == W0
    assert np.isnan(f["robot_pose"][0, :14]).all()
    assert ds.meta["session_time_s"].tolist() == pytest.approx([5.0, 16.0, 26.0])
    assert any("stream face: not in the recording" in w for w in warnings)


def test_a_gap_gives_a_masked_step_and_invalid_eyes_mask_the_eye_features(tmp_path):
    world = moving_world()
    follow = world["participant_pose"]
    world["participant_pose"] = lambda t: None if 16.3 < t < 16.9 else follow(t)
    world["face"] = lambda t: face(t, eye=not 17.5 <= t <= 18.5)
    raw = [("robot_pose", 14.01, {"x": 1.0})]  # damaged: no y, no yaw
    build_session(
        tmp_path / "data",
        pauses=[Pause(20.0, 2.0)],
        end_s=21.0,
        streams=world,
        state=STATE,
        raw=raw,
    )
    ds, _, warnings = export(tmp_path / "data", tmp_path / "out")
    f = ds.features
    t = steps_before(20.0)
    gap = np.flatnonzero(~f["participant_pose_mask"][0])
    assert t[gap].tolist() == pytest.approx([16.6])  # 0.3 s from the nearest sample each way
    assert np.isnan(f["participant_pose"][0, gap]).all()
    assert f["robot_pose_mask"][0].all()  # the robot stream has no gap
    eye_masked = ~f["facial_mask"][0, :, 0]
    assert t[eye_masked].tolist() == pytest.approx([17.6, 17.8, 18.0, 18.2, 18.4])
    assert f["facial_mask"][0, :, N_EYE:].all()  # the lips were tracked all along
    assert np.isnan(f["facial"][0, eye_masked, :N_EYE]).all()
    assert [w for w in warnings if "robot_pose" in w and "damaged" in w and "se_hand" in w]
    np.testing.assert_allclose(f["robot_pose"][0, :, 0], 1.0 + 0.5 * t, atol=1e-5)


def test_a_missing_stream_is_a_warning_and_a_masked_feature(tmp_path):
    world = moving_world()
    del world["face"]
    build_session(
        tmp_path / "data",
        pauses=[Pause(12.0, 2.0)],
        end_s=13.0,
        streams=world,
        state={"goal": STATE["goal"]},
    )
    ds, report, warnings = export(tmp_path / "data", tmp_path / "out")
    assert report.samples == 1
    assert any("se_hand" in w and "stream face" in w and "masked" in w for w in warnings)
    assert any("se_hand" in w and "stream occupancy" in w for w in warnings)
    assert not ds.features["facial_mask"].any() and np.isnan(ds.features["facial"]).all()
    assert not ds.features["occupancy_mask"].any() and (ds.features["occupancy"] == -1).all()
    assert ds.features["participant_pose_mask"].all() and ds.features["goal_mask"].all()
    assert ds.manifest["warnings"] == warnings


def test_a_session_recorded_in_two_parts_exports_as_one(tmp_path):
    # A server restart starts <id>.1.mcap; a window may reach back into the first part.
    pauses = [Pause(10.0, 2.0), Pause(20.0, 2.0)]
    for name, split in (("whole", None), ("parts", 16.0)):
        paths = build_session(
            tmp_path / name,
            pauses=pauses,
            end_s=21.0,
            streams=moving_world(),
            state=STATE,
            split_at_s=split,
        )
        assert len(paths) == (1 if split is None else 2)
    whole, _, _ = export(tmp_path / "whole", tmp_path / "whole-out")
    parts, _, warnings = export(tmp_path / "parts", tmp_path / "parts-out")
    assert warnings == [] and len(parts) == 2
    assert [s["path"] for s in parts.manifest["sources"]] == [
        "recordings/se_hand.mcap",
        "recordings/se_hand.1.mcap",
    ]
    for name, array in whole.features.items():
        np.testing.assert_array_equal(parts.features[name], array, err_msg=name)
    assert parts.features["robot_pose_mask"].all()


def test_only_answered_prompts_are_samples_unless_all_prompts_are_asked_for(tmp_path):
    pauses = [Pause(10.0, 2.0), Pause(20.0, 2.0, outcome="skipped")]
    build_session(tmp_path / "data", pauses=pauses, end_s=21.0, streams=moving_world(), state=STATE)
    ds, _, _ = export(tmp_path / "data", tmp_path / "answered")
    assert ds.meta["prompt_id"].tolist() == ["p0001"]
    ds, _, _ = export(tmp_path / "data", tmp_path / "all", all_prompts=True)
    assert ds.meta["outcome"].tolist() == ["answered", "skipped"]
    assert ds.labels["ratings"][1].tolist() == [0, 0, 0] and ds.labels["low"][1].tolist() == [
        -1,
        -1,
        -1,
    ]
    assert ds.features["robot_pose_mask"][1].all()  # its window is there all the same


def test_the_export_command_writes_the_dataset_and_refuses_to_overwrite_it(tmp_path, capsys):
    import argparse

    from storage.cli import add_parsers

    build_session(
        tmp_path / "data",
        pauses=[Pause(10.0, 2.0)],
        end_s=11.0,
        streams=moving_world(),
        state=STATE,
    )
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    argv = [
        "export",
        "--data-dir",
        str(tmp_path / "data"),
        "--out",
        str(tmp_path / "out"),
        "--session",
        "se_hand",
        "--max-people",
        "3",
        "--fov-deg",
        "120",
        "--quiet",
    ]
    args = parser.parse_args(argv)
    assert args.func(args) == 0
    assert "exported 1 sample from 1 session to" in capsys.readouterr().out
    ds = load_dataset(tmp_path / "out")
    assert ds.manifest["options"]["max_people"] == 3 and ds.manifest["options"]["fov_deg"] == 120
    assert ds.manifest["options"]["rear_fov_deg"] == 120
    args = parser.parse_args(argv)
    assert args.func(args) == 2
    assert "already holds an export; pass --force" in capsys.readouterr().err
    args = parser.parse_args(argv[:-1] + ["--session", "se_unknown", "--quiet"])
    assert args.func(args) == 2 and "not in the database: se_unknown" in capsys.readouterr().err


def test_the_occupancy_embedding_uses_a_local_resnet18_state_dict(tmp_path):
    import torch  # the resnet extra is in the test extra: a missing install fails here

    from storage.occupancy import ResNet18Encoder, build_resnet18, save_random_weights

    # torchvision's resnet18 layout: 122 entries, e.g. the projection shortcut of layer 2.
    keys = list(build_resnet18().state_dict())
    assert len(keys) == 122 and "layer2.0.downsample.0.weight" in keys and keys[-1] == "fc.bias"
    weights = save_random_weights(tmp_path / "resnet18.pt", seed=3)
    streams, state = rotated_world()
    build_session(
        tmp_path / "data", pauses=[Pause(4.0, 1.0)], end_s=5.0, streams=streams, state=state
    )
    ds, _, _ = export(tmp_path / "data", tmp_path / "out", window_s=1.0, resnet_weights=weights)
    emb = ds.features["map_resnet18"]
    assert emb.shape == (1, 5, 512) and emb.dtype == np.float32 and np.isfinite(emb).all()
    assert ds.manifest["feature_groups"]["occupancy"] == [
        "occupancy",
        "occupancy_mask",
        "map_resnet18",
    ]
    assert ds.manifest["options"]["resnet_weights"] == "resnet18.pt"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    assert ds.manifest["options"]["resnet_weights_sha256"] == digest
    direct = ResNet18Encoder(weights).embed(ds.features["occupancy"][0])
    np.testing.assert_allclose(emb[0], direct, rtol=1e-5, atol=1e-6)
    assert torch.is_tensor(torch.load(weights, weights_only=True)["conv1.weight"])
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a torch state_dict file"):
        ResNet18Encoder(tmp_path / "bad.pt")
    torch.save({"conv1.weight": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a torchvision-layout ResNet-18"):
        ResNet18Encoder(tmp_path / "other.pt")


def test_the_options_name_the_resnet_weights_by_content_as_well_as_by_file_name(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "resnet18.pt").write_bytes(b"one set of weights")
    (tmp_path / "b" / "resnet18.pt").write_bytes(b"another set of weights")
    a = ExportOptions(resnet_weights=tmp_path / "a" / "resnet18.pt").as_dict()
    b = ExportOptions(resnet_weights=tmp_path / "b" / "resnet18.pt").as_dict()
    assert a["resnet_weights"] == b["resnet_weights"] == "resnet18.pt"
    assert a["resnet_weights_sha256"] == hashlib.sha256(b"one set of weights").hexdigest()
    assert b["resnet_weights_sha256"] == hashlib.sha256(b"another set of weights").hexdigest()
    none = ExportOptions().as_dict()
    assert none["resnet_weights"] is None and none["resnet_weights_sha256"] is None
    with pytest.raises(ExportError, match="cannot read the ResNet-18 weights"):
        ExportOptions(resnet_weights=tmp_path / "missing.pt")
    # A model file's options, read back from such a manifest: the key is additive.
    from storage.model import options_from_manifest

    assert options_from_manifest({"options": a}) == ExportOptions()


# ------------------------------------------------------------------- simulated sessions, for real

SIM_TIME_SCALE = 20.0  # faster and the simulated world falls behind the clock on a busy machine
SIM_PARTICIPANTS = ("P01", "P02", "P03", "P04", "P05", "P06")
_SIMULATED: dict[str, Path] = {}  # this process's simulated study, shared with test_baseline


def short_study() -> str:
    """The paper's protocol with two tasks of at most 72 s: four prompts each, in half the time
    of the full four-task session."""
    return study_toml(
        {"tasks": default_study_data()["tasks"][:2], "tasks.*.max_duration_s": 72.0},
        name="export-test-two-tasks",
    )


async def _run_sessions(server: LiveServer, study_id: str) -> list[str]:
    gate = asyncio.Semaphore(2)

    async def one(i: int, code: str) -> str:
        async with gate:
            return await run_session(
                server, study_id, code=code, seed=100 + i, sim_seed=i + 1, seconds=240
            )

    return await asyncio.gather(*(one(i, c) for i, c in enumerate(SIM_PARTICIPANTS)))


def simulated_study(tmp_path_factory) -> Path:
    """A data folder with one completed session per participant, from a real server on loopback
    and the simulator over websockets, made once per test run: pytest-xdist's workers share the
    run's temporary folder, and the first to take its lock makes the study for all of them (the
    others wait, where each made its own before: 30 s of two cores)."""
    if "data" not in _SIMULATED:
        worker = os.environ.get("PYTEST_XDIST_WORKER")
        root = tmp_path_factory.getbasetemp()
        root = root.parent if worker else root  # the workers' folders lie side by side
        data_dir, done = root / "simulated-study", root / "simulated-study.done"
        with open(root / "simulated-study.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if not done.exists():  # not made yet, or its maker failed half-way: start afresh
                shutil.rmtree(data_dir, ignore_errors=True)
                data_dir.mkdir()
                server = LiveServer(data_dir, time_scale=SIM_TIME_SCALE)
                try:
                    server.start()
                    study = server.api("POST", "/api/studies", text_body=short_study())
                    asyncio.run(_run_sessions(server, study["id"]))
                finally:
                    server.stop()
                done.touch()
        _SIMULATED["data"] = data_dir
    return _SIMULATED["data"]


@pytest.fixture
def sim_data(tmp_path_factory) -> Path:
    return simulated_study(tmp_path_factory)


def _tree(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_simulated_sessions_export_to_the_documented_shapes_and_twice_identically(
    sim_data, tmp_path
):
    db = Database(f"sqlite:///{sim_data / 'sean-together.db'}")
    sessions = db.list_sessions()
    answered = {
        s.id: [p for p in db.prompts(session_id=s.id) if p.outcome == "answered"] for s in sessions
    }
    db.close()
    ds, report, warnings = export(sim_data, tmp_path / "a")
    n = sum(len(v) for v in answered.values())
    assert len(ds) == report.samples == n > 0 and report.sessions == len(sessions) == 6
    assert warnings == []
    T = 40
    shapes = {
        "facial": (n, T, 73),
        "facial_mask": (n, T, 73),
        "participant_pose": (n, T, 4),
        "nearby_agents_pose": (n, T, 10, 4),
        "nearby_agents_mask": (n, T, 10),
        "goal": (n, T, 2),
        "gaze_direction": (n, T, 3),
        "occupancy": (n, T, 72, 72),
        "robot_pose": (n, T, 3),
        "step_wall_ns": (n, T),
    }
    for name, shape in shapes.items():
        assert ds.features[name].shape == shape, name
        assert list(ds.manifest["features"][name]["shape"]) == ["N", *shape[1:]]
    assert ds.labels["ratings"].shape == (n, 3) and ds.labels["ratings"].dtype == np.int8
    assert ((ds.labels["ratings"] >= 1) & (ds.labels["ratings"] <= 5)).all()
    assert set(np.unique(ds.labels["low"])) <= {0, 1}
    np.testing.assert_array_equal(ds.labels["low"][:, 0], ds.labels["ratings"][:, 0] <= 2)
    np.testing.assert_array_equal(ds.labels["low"][:, 1], ds.labels["ratings"][:, 1] >= 4)
    assert set(ds.meta["phase"].tolist()) == {"before", "after"}
    assert set(ds.meta["participant_code"].tolist()) == set(SIM_PARTICIPANTS)
    assert set(ds.meta["behaviour_before"].tolist()) | set(ds.meta["behaviour_after"].tolist()) <= {
        "nav_stack",
        "spinning",
        "wrong_way",
    }
    assert (ds.meta["session_time_s"] >= ds.meta["active_time_s"] - 1e-6).all()
    # The features are there for most steps: the simulator sends every stream (on a busy
    # machine its world may fall behind the clock and skip some time, which is then masked).
    assert ds.features["robot_pose_mask"].mean() > 0.75
    assert ds.features["participant_pose_mask"].mean() > 0.75
    assert ds.features["facial_mask"].mean() > 0.7
    # Values where masked are NaN, never zeros passed off as data.
    assert np.isnan(ds.features["participant_pose"][~ds.features["participant_pose_mask"]]).all()
    masked = ds.features["participant_pose_mask"]
    assert np.isfinite(ds.features["participant_pose"][masked]).all()
    # The participant follows: within a few metres of the robot.
    assert np.nanmax(np.abs(ds.features["participant_pose"][..., :2])) < 6.0
    # The manifest lists every recording with its checksum.
    for source in ds.manifest["sources"]:
        path = sim_data / source["path"]
        assert source["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert source["status"] == "read"

    export(sim_data, tmp_path / "b")
    assert _tree(tmp_path / "a") == _tree(tmp_path / "b")


def without_messages(src: Path, dst: Path, drop: Callable[[str, bytes], bool]) -> int:
    """A copy of the recording `src` without the messages `drop` picks (by topic and data),
    written with the mcap library's writer; how many were left out."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    dropped = 0
    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        reader = make_reader(f_in)
        header = reader.get_header()
        writer = Writer(f_out)
        writer.start(profile=header.profile, library=header.library)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if drop(channel.topic, message.data):
                dropped += 1
                continue
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(
                channels[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        writer.finish()
    return dropped


def test_a_recording_that_lost_a_stop_is_exported_from_the_event_log_as_the_whole_one_is(
    sim_data, tmp_path
):
    """A part cut short by a crash loses the engine's last effects, and the rebuilt session
    starts again in the next part: a start while running. What else the lost tail held is not
    in the recording, so the export takes the session's effects from the event log, says so,
    and its windows are those of the whole recording. Here the first task's end is left out,
    so the second task starts while the first is running."""
    data = tmp_path / "data"
    shutil.copytree(sim_data, data)
    db = Database(f"sqlite:///{data / 'sean-together.db'}")
    first = sorted(db.list_sessions(), key=lambda s: (s.created_at, s.id))[0]
    db.close()
    part = data / "recordings" / f"{first.id}.mcap"
    ends: list[bytes] = []

    def first_task_end(topic: str, payload: bytes) -> bool:
        if topic == "/protocol/effects" and json.loads(payload)["kind"] == "task_ended":
            ends.append(payload)
            return len(ends) == 1
        return False

    assert without_messages(sim_data / "recordings" / part.name, part, first_task_end) == 1
    assert len(ends) == 2  # the second task's end is kept
    warnings: list[str] = []
    export_dataset(
        data, tmp_path / "out", sessions=[first.id], progress=False, warn=warnings.append
    )
    ds = load_dataset(tmp_path / "out")
    text = "\n".join(warnings)
    assert "without the stop before 1 later start(s) (a part cut short)" in text, text
    assert "taken from the database's event log instead" in text, text
    export_dataset(sim_data, tmp_path / "whole", sessions=[first.id], progress=False)
    whole = load_dataset(tmp_path / "whole")
    assert ds.meta["prompt_id"].tolist() == whole.meta["prompt_id"].tolist()
    assert ds.meta["task_index"].tolist().count(1) > 0  # windows in the second task
    for name, array in whole.features.items():
        np.testing.assert_array_equal(ds.features[name], array, err_msg=name)


def test_a_truncated_recording_is_read_as_far_as_it_goes_and_a_garbage_one_is_skipped(
    sim_data, tmp_path
):
    data = tmp_path / "data"
    shutil.copytree(sim_data, data)
    db = Database(f"sqlite:///{data / 'sean-together.db'}")
    first, second, *_ = sorted(db.list_sessions(), key=lambda s: (s.created_at, s.id))
    answered = [p for p in db.prompts(session_id=first.id) if p.outcome == "answered"]
    db.close()
    cut = data / "recordings" / f"{first.id}.mcap"
    content = cut.read_bytes()
    cut.write_bytes(content[: int(len(content) * 0.6)])  # as if the server died there
    (data / "recordings" / f"{second.id}.mcap").write_bytes(b"this is not an MCAP file" * 100)

    ds, report, warnings = export(data, tmp_path / "out")
    text = "\n".join(warnings)
    assert f"session {first.id}: {first.id}.mcap has no readable summary" in text
    assert "cut short" in text
    # The pauses after the cut are rebuilt from the database's event log.
    assert "pauses taken from the database's event log" in text
    assert f"session {second.id}: recording {second.id}.mcap cannot be read" in text
    assert [s["session_id"] for s in report.skipped_sessions] == [second.id]
    mine = ds.meta["session_id"] == first.id
    assert mine.sum() == len(answered)
    # The windows in the part that is left are as an export of the whole file gives them (on a
    # busy machine the simulated world may have fallen behind, so compare, not threshold);
    # those after the cut have no data.
    whole, _, _ = export(sim_data, tmp_path / "whole")
    first_whole = np.flatnonzero(whole.meta["session_id"] == first.id)[0]
    first_cut = np.flatnonzero(mine)[0]
    for name, array in whole.features.items():
        np.testing.assert_array_equal(
            ds.features[name][first_cut], array[first_whole], err_msg=name
        )
    assert ds.features["robot_pose_mask"][first_cut].any()
    assert not ds.features["robot_pose_mask"][np.flatnonzero(mine)[-1]].any()
    statuses = {s["session_id"]: s["status"] for s in ds.manifest["sources"]}
    assert statuses[first.id] == "read without index (no summary)"
    assert statuses[second.id].startswith("unreadable")


def test_a_step_at_a_pause_boundary_holds_the_values_of_its_own_wall_time(tmp_path):
    # The real world goes on during a pause: the robot's x is the wall time in seconds, so any
    # step whose values came from the other side of a pause is off by the pause's length.
    pauses = [Pause(15.0, 5.0), Pause(20.0, 2.0), Pause(25.0, 4.0), Pause(30.0, 2.0)]

    def robot(t):
        # No robot frame in the 0.1 s before the pause at 15 (tracking lost), none in the 0.45 s
        # after the resume at 25: the nearest frame of those steps is across the pause.
        if 14.9 < t <= 15.0 or 25.0 < t < 25.45:
            return None
        return {"x": (_wall(t, pauses) - W0) / NS, "y": 0.0, "yaw": 0.0}

    def participant(t):
        return {"x": (_wall(t, pauses) - W0) / NS - 1.5, "y": 0.0, "yaw": 0.0}

    build_session(
        tmp_path / "data",
        pauses=pauses,
        end_s=31.0,
        streams={"robot_pose": robot, "participant_pose": participant},
    )
    ds, _, _ = export(tmp_path / "data", tmp_path / "out")
    f = ds.features
    ok = f["robot_pose_mask"]
    wall_s = (f["step_wall_ns"] - W0) / NS
    assert ok[1].sum() == 40 and ok[3].sum() == 39
    # Every step's robot is where the robot was at the step's wall time (within the 0.1 s to
    # its nearest frame), and the participant's offset holds.
    np.testing.assert_allclose(f["robot_pose"][ok][:, 0], wall_s[ok], atol=0.1 + 1e-4)
    np.testing.assert_allclose(f["participant_pose"][ok][:, 0], -1.5, atol=0.1 + 1e-4)
    # p0002's step at active 15.0 is the moment the pause began, with the values of then.
    k = int(np.flatnonzero(np.isclose(steps_before(20.0), 15.0))[0])
    assert f["step_wall_ns"][1, k] == _wall(15.0, pauses)
    assert f["robot_pose"][1, k, 0] == pytest.approx(14.9, abs=1e-4)
    # p0004's step at active 25.2 has no frame of its own stretch within the tolerance: masked,
    # not filled with the robot of 4 s earlier.
    k = int(np.flatnonzero(np.isclose(steps_before(30.0), 25.2))[0])
    assert not ok[3, k] and np.isnan(f["robot_pose"][3, k]).all()
    assert f["step_wall_ns"][3, k] == _wall(25.2, pauses)
