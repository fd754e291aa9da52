"""A window's streams take only the frames around its steps, found by bisection on the publish
times (`storage.export.resample.bracketing`), not every frame mapped to active time: the
brackets must be those of every frame, to the bit, whatever the timeline (pauses, pauses of no
wall time, task changes at one instant), the frames (ties, frames in paused time, at a step's
very time) and the damaged frames (left out, the steps around them bracketed again)."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, note, settings
from hypothesis import strategies as st

from storage.export.features import parse_pose
from storage.export.live import BufferedFrames, pack
from storage.export.resample import Stream, brackets
from storage.export.timeline import Timeline, window_steps

T0 = 1_000_000  # wall time of the first task's start; time in units of 10 ms here


def every_frame(pub, timeline, lo, hi, steps, step_seg, tol, bad):
    """The rule as it reads: every frame mapped to active time, those of the window kept,
    brackets over them all; a damaged frame a step needs is dropped and the steps bracketed
    again. Returns the brackets, the frames (indices into pub) they index, and the damaged."""
    active, seg = timeline.to_active(pub)
    keep = np.flatnonzero((seg >= 0) & (active >= lo) & (active <= hi))
    damaged = 0
    while True:
        br = brackets(active[keep], seg[keep], steps, step_seg, tol)
        failed = {int(keep[i]) for i in br.needed()} & bad
        if not failed:
            return br, keep, damaged
        damaged += len(failed)
        keep = np.array([i for i in keep.tolist() if i not in failed], np.int64)


def grid(lo: int, hi: int):
    """Times mostly on a 5-unit grid, which the steps, the effects and the frames share (so
    that frames fall at a step's very time and at segments' ends), sometimes off it."""
    return st.one_of(st.integers(lo // 5, hi // 5).map(lambda x: 5 * x), st.integers(lo, hi))


@st.composite
def sessions(draw):
    """Effects (a task started, then pauses, resumes and task changes, some at one instant),
    frames published around them (ties, paused time), some of them damaged, and a window."""
    due, active, task = T0, 0, 0
    effects = [{"kind": "task_started", "due": due, "active": 0, "task_index": 0}]
    running = True
    for _ in range(draw(st.integers(0, 5))):
        if running:
            run = draw(grid(0, 300))
            due += run
            active += draw(st.one_of(st.just(run), st.integers(0, run)))
            kind = draw(st.sampled_from(["pause", "task_ended"]))
            effects.append({"kind": kind, "due": due, "active": active})
        else:
            due += draw(st.sampled_from([0, 0, 1, 5, 50]))
            task += 1
            kind = draw(st.sampled_from(["resume", "task_started"]))
            effects.append({"kind": kind, "due": due, "active": active, "task_index": task})
        running = not running
    span = due - T0 + 400
    size = draw(st.sampled_from([8, 40, 300]))  # sparse frames: a step's next one is its own
    pub = np.sort(np.array(draw(st.lists(grid(-50, span), max_size=size)), np.int64) + T0)
    bad = set(draw(st.lists(st.integers(0, len(pub)), max_size=size // 2)))
    end = draw(grid(0, active + 200))
    step_ns = draw(st.sampled_from([5, 20, 35]))
    tol = draw(st.sampled_from([0, 5, 20, 60]))
    return effects, pub, bad, end, step_ns, tol


STARTED = {"kind": "task_started", "due": T0, "active": 0, "task_index": 0}


@settings(max_examples=300, deadline=None)
@given(sessions())
# A frame at a step's very time, and the one after it that only that step takes.
@example(([STARTED], np.array([100, 101, 102, 103, 104, 106]) + T0, set(), 110, 5, 5))
# A pause of no wall time: the frame at its instant is the next segment's.
@example(
    (
        [
            STARTED,
            {"kind": "pause", "due": T0 + 100, "active": 100},
            {"kind": "resume", "due": T0 + 100, "active": 100, "task_index": 1},
        ],
        np.array([79, 90, 97, 100, 104]) + T0,
        set(),
        100,
        20,
        5,
    )
)
def test_the_frames_around_the_steps_bracket_as_every_frame_does(session):
    effects, pub, bad, end, step_ns, tol = session
    note(f"{effects} pub={(pub - T0).tolist()} bad={bad} end={end} step={step_ns} tol={tol}")
    timeline = Timeline.from_effects(effects)
    end_wall = int(timeline.to_wall(np.array([end]))[0][0])
    steps = window_steps(
        timeline,
        end,
        end_wall if end_wall >= 0 else T0,
        count=12,
        step_ns=step_ns,
        tolerance_ns=tol,
    )
    # Each frame says which it is (x); a damaged one has no y and no yaw.
    data = [pack({"x": i} if i in bad else {"x": i, "y": 0, "yaw": 0}) for i in range(len(pub))]
    frames = BufferedFrames(pub, data, {})
    stream = Stream("robot_pose", frames, timeline, steps.first, steps.end, parse_pose)
    got = stream.resolve(steps.active, steps.seg, tol)
    want, kept, damaged = every_frame(
        pub, timeline, steps.first, steps.end, steps.active, steps.seg, tol, bad
    )

    np.testing.assert_array_equal(got.ok, want.ok)
    ok = want.ok
    assert got.w[ok].tobytes() == want.w[ok].tobytes()  # the very weights
    decoded = stream.decoded
    frame_of = np.array([decoded[i][0] if i in decoded else -1 for i in range(len(stream.t))])
    frame_of = frame_of.astype(np.int64)
    for ours, theirs in ((got.a, want.a), (got.b, want.b)):
        np.testing.assert_array_equal(frame_of[ours[ok]], kept[theirs[ok]])
    np.testing.assert_array_equal(got.prev >= 0, want.prev >= 0)
    ours, theirs = got.prev[got.prev >= 0], want.prev[want.prev >= 0]
    np.testing.assert_array_equal(frame_of[ours], kept[theirs])
    assert stream.damaged == damaged
    # The frames taken are the window's own: at their active times, in their segments.
    active, seg = timeline.to_active(pub)
    taken = frame_of[frame_of >= 0]
    assert (seg[taken] >= 0).all() and (active[taken] >= steps.first).all()
    assert len(stream.t) <= 2 * len(steps.active)
