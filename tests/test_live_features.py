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


def live_windows(recording) -> tuple[dict[str, dict[str, np.ndarray]], LiveBuffer, int]:
    """Replay a recording in its file order (the order the server received and wrote it) into
    a live buffer; each prompt's window as soon as every stream's frames up to its opening are
    in. Returns the windows by prompt id, the buffer and the number of frames fed."""
    buffer, windows, pending, fed = LiveBuffer(), {}, [], 0
    _, stream = read_records(recording)
    for channel, message in stream:
        if channel.topic == "/protocol/effects":
            effect = json.loads(message.data)
            buffer.add_effect(effect)
            if effect["kind"] == "pause":
                pending.append((effect["prompt"]["id"], effect["active"], effect["due"]))
        elif channel.topic.startswith("/world/"):
            buffer.add_frame(
                channel.topic.removeprefix("/world/"),
                message.publish_time,
                json.loads(message.data),
            )
            fed += 1
        for prompt in [p for p in pending if buffer.ready(p[2])]:
            windows[prompt[0]] = buffer.window(prompt[1], prompt[2])
            pending.remove(prompt)
    for prompt_id, active, due in pending:  # the streams ended before showing a later frame
        windows[prompt_id] = buffer.window(active, due)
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

    windows, buffer, fed = live_windows(server.data_dir / "recordings" / f"{sid}.mcap")
    assert len(buffer) < fed / 3  # bounded: the last window's worth, not the session
    # The comparison is of data (at least a window's worth, even when a busy machine made the
    # simulated world fall behind and its frames late).
    assert ds.features["robot_pose_mask"].sum() >= 40 and ds.features["facial_mask"].any()
    for i, prompt_id in enumerate(ds.meta["prompt_id"].tolist()):
        live = windows[prompt_id]
        assert set(live) == set(ds.features)
        for name, exported in ds.features.items():
            assert live[name].dtype == exported.dtype, name
            np.testing.assert_array_equal(live[name], exported[i], err_msg=f"{prompt_id} {name}")
