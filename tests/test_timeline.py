"""The map between wall and active time (`storage.export.timeline`) across a server restart:
the first part of the recording was cut short by the crash, after the session had paused, and
the pause is not in it; the rebuilt session resumes in the next part, at the active time its
event log gives. Each active time maps to one wall time, in the part where it was run."""

from __future__ import annotations

import numpy as np

from storage.export.timeline import Segment, Timeline

S = 1_000_000_000
W1 = 1_000 * S  # the first server's clock at the task's start
W2 = 5_000 * S  # the rebuilt server's clock at its resume


def effects_across_a_restart() -> list[dict]:
    return [
        {"kind": "task_started", "due": W1, "active": 0, "task_index": 0},
        {"kind": "pause", "due": W1 + 36 * S, "active": 36 * S},
        {"kind": "resume", "due": W1 + 43 * S, "active": 36 * S},
        # Paused at 50 s of active time (W1 + 57 s), then killed: the part ends before it.
        {"kind": "resume", "due": W2, "active": 50 * S},
        {"kind": "pause", "due": W2 + 6 * S, "active": 56 * S},
    ]


def test_a_start_while_running_ends_the_stretch_at_the_active_time_it_names():
    timeline = Timeline.from_effects(effects_across_a_restart())
    assert timeline.stops_lost == 1  # the export takes the effects from the event log then
    assert timeline.segments == [
        Segment(W1, 0, 36 * S, 0),
        Segment(W1 + 43 * S, 36 * S, 14 * S, 0),
        Segment(W2, 50 * S, 6 * S, 0),
    ]
    wall, seg = timeline.to_wall(np.array([49 * S, 51 * S, 56 * S]))
    assert wall.tolist() == [W1 + 56 * S, W2 + 1 * S, W2 + 6 * S]
    assert seg.tolist() == [1, 2, 2]
    # After the pause that the part lost, the first server's wall time is not running time.
    active, seg = timeline.to_active(np.array([W1 + 56 * S, W1 + 58 * S, W2 + 1 * S]))
    assert seg.tolist() == [1, -1, 2]
    assert active.tolist()[::2] == [49 * S, 51 * S]


def test_a_resume_at_the_very_moment_of_a_start_is_the_same_stretch():
    timeline = Timeline.from_effects(
        [
            {"kind": "task_started", "due": W1, "active": 0, "task_index": 0},
            {"kind": "resume", "due": W1, "active": 0},
            {"kind": "task_ended", "due": W1 + 10 * S, "active": 10 * S},
        ]
    )
    assert timeline.segments == [Segment(W1, 0, 10 * S, 0)]
    assert timeline.stops_lost == 0


def test_a_task_start_while_running_ends_the_earlier_tasks_stretch():
    """The first task's end was lost with the part's tail: its stretch ends at the second
    task's start, and keeps its own task index."""
    timeline = Timeline.from_effects(
        [
            {"kind": "task_started", "due": W1, "active": 0, "task_index": 0},
            {"kind": "task_started", "due": W1 + 30 * S, "active": 20 * S, "task_index": 1},
            {"kind": "task_ended", "due": W1 + 40 * S, "active": 30 * S},
        ]
    )
    assert timeline.segments == [
        Segment(W1, 0, 20 * S, 0),
        Segment(W1 + 30 * S, 20 * S, 10 * S, 1),
    ]
    assert timeline.stops_lost == 1
    first, last, _ = timeline.wall_ranges(0, 30 * S)
    assert first.tolist() == [W1, W1 + 30 * S]
    assert last.tolist() == [W1 + 20 * S, W1 + 40 * S]
