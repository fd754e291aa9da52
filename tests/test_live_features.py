"""One feature pipeline, two drivers: the live buffer (storage.export.live), fed frame by frame
as the server receives them, gives every prompt the very arrays the export of the finished
recording gives it (float32, NaN where masked), in VR and in the real world."""

from __future__ import annotations

import json

import numpy as np
import pytest

from storage.dataset import load_dataset
from storage.export import export_dataset
from storage.export.live import LiveBuffer
from storage.mcapfile import read_records
from tests.sessions import one_task_study, run_session


def live_windows(
    recording, *, late: bool = False
) -> tuple[dict[str, dict[str, np.ndarray]], LiveBuffer, int]:
    """Replay a recording in its file order (the order the server received and wrote it) into
    a live buffer; each prompt's window as soon as every stream's frames up to its opening are
    in, or (`late`) every one only after the whole recording, the prompts held meanwhile
    (`LiveBuffer.hold`, as a session rebuilt after a restart holds those it reads back). Returns
    the windows by prompt id, the buffer and the number of frames fed."""
    buffer, windows, pending, fed = LiveBuffer(), {}, [], 0

    def hold() -> None:  # the earliest prompt still waiting, as the prediction process holds it
        buffer.hold(min((p[1] for p in pending), default=None))

    _, stream = read_records(recording)
    for channel, message in stream:
        if channel.topic == "/protocol/effects":
            effect = json.loads(message.data)
            buffer.add_effect(effect)
            if effect["kind"] == "pause":
                pending.append((effect["prompt"]["id"], effect["active"], effect["due"]))
                hold()
        elif channel.topic.startswith("/world/"):
            buffer.add_frame(
                channel.topic.removeprefix("/world/"),
                message.publish_time,
                json.loads(message.data),
            )
            fed += 1
        for prompt in [p for p in pending if buffer.ready(p[2]) and not late]:
            windows[prompt[0]] = buffer.window(prompt[1], prompt[2])
            pending.remove(prompt)
            hold()
    while pending:  # late, or the streams ended before showing a later frame
        prompt_id, active, due = pending[0]
        windows[prompt_id] = buffer.window(active, due)
        pending.pop(0)
        hold()
    return windows, buffer, fed


@pytest.mark.parametrize("mode", ["vr", "real"])
async def test_the_live_buffer_gives_every_prompt_the_exported_features(
    server_factory, tmp_path, mode
):
    server = server_factory(time_scale=40.0)
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    sid = await run_session(server, study["id"], mode=mode, seed=11)
    server.stop()
    report = export_dataset(server.data_dir, tmp_path / "out", progress=False, warn=lambda _m: None)
    ds = load_dataset(tmp_path / "out")
    assert report.samples == len(ds) >= 3

    recording = server.data_dir / "recordings" / f"{sid}.mcap"
    windows, buffer, fed = live_windows(recording)
    assert len(buffer) < fed / 3  # bounded: the last window's worth, not the session
    # Every prompt's window made after the whole session, as for prompts read back after a
    # restart: the held prompts' frames survive the trims (which did run: the buffer is bounded
    # by the first prompt's reach, not the session's).
    late, held, _ = live_windows(recording, late=True)
    assert len(held) < fed
    # The comparison is of data (at least a window's worth, even when a busy machine made the
    # simulated world fall behind and its frames late).
    assert ds.features["robot_pose_mask"].sum() >= 40 and ds.features["facial_mask"].any()
    for i, prompt_id in enumerate(ds.meta["prompt_id"].tolist()):
        for live in (windows[prompt_id], late[prompt_id]):
            assert set(live) == set(ds.features)
            for name, exported in ds.features.items():
                assert live[name].dtype == exported.dtype, name
                np.testing.assert_array_equal(
                    live[name], exported[i], err_msg=f"{prompt_id} {name}"
                )


def test_frames_out_of_arrival_order_give_the_same_windows():
    """The buffer's fast paths (a stream that came in publish-time order is sliced, its oldest
    frames dropped as a prefix) and its general ones (sorted, dropped by mask) agree: a session's
    frames fed in order and fed with every message's ticks reversed give the same windows,
    trimmed alike (the two gaze frames of a tick share its time: their arrival order holds);
    frames without data (a closed recorder's) and of other kinds are left out."""
    from clients.simulator.load import TICK_NS, tick_frames
    from storage.export.live import pack

    t0, s = 10**18, 10**9
    effects = [
        {"kind": "task_started", "due": t0, "active": 0, "task_index": 0},
        {"kind": "pause", "due": t0 + 10 * s, "active": 10 * s},
        {"kind": "resume", "due": t0 + 11 * s, "active": 10 * s},
    ]
    seqs = {name: 0 for name in ("robot_pose", "participant_pose", "pedestrians", "gaze", "face")}
    messages = []  # each: its ticks' frames, in order and with the ticks reversed
    for tick in range(0, 25 * 60, 10):
        ticks = [
            [(f["stream"], t, pack(f["data"])) for f in tick_frames(seqs, t)]
            for t in (t0 + k * TICK_NS for k in range(tick, tick + 10))
        ]
        odd = [("robot_pose", t0, None), ("lidar", t0, b"{}")]
        messages.append((sum(ticks, []) + odd, sum(ticks[::-1], []) + odd))
    ordered, reversed_ = LiveBuffer(), LiveBuffer()
    for buffer in (ordered, reversed_):
        for effect in effects:
            buffer.add_effect(effect)
    windows = {}
    for i, (in_order, ticks_reversed) in enumerate(messages):
        ordered.add_frames(in_order)
        reversed_.add_frames(ticks_reversed)
        wall = (i + 1) * 10 * TICK_NS - s  # every 2.5 s, a window ending 1 s before the frames
        if i % 15 == 14 and not 10 * s <= wall <= 11 * s:
            end = wall if wall < 10 * s else wall - s  # active time (the pause took 1 s)
            windows[end] = ordered.window(end, t0 + wall), reversed_.window(end, t0 + wall)
    assert ordered._columns["gaze"].ordered and not reversed_._columns["gaze"].ordered
    assert len(ordered) == len(reversed_)  # trimmed alike, of the oldest and the paused frames
    for buffer in (ordered, reversed_):
        held = buffer._columns["gaze"].times()
        assert held.min() > t0 + 5 * s and not ((held > t0 + 10 * s) & (held < t0 + 11 * s)).any()
    assert any(w["robot_pose_mask"].all() for w, _ in windows.values())
    for end, (a, b) in windows.items():
        assert set(a) == set(b)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"{end} {name}")
    # What a window keeps of a stream's frames: one run (a slice) or any other selection.
    frames = reversed_._columns["gaze"].frames()
    for keep in (np.arange(len(frames)) % 3 == 0, np.arange(len(frames)) >= 7):
        taken = frames.take(keep)
        assert taken.pub.tolist() == frames.pub[keep].tolist()
        picked = [frames._data[i] for i in np.flatnonzero(keep).tolist()]
        assert len(taken._data) == len(picked)
        assert all(a is b for a, b in zip(taken._data, picked))  # the frames, not equal ones
