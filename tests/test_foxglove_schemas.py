"""Every `foxglove.*` message a recording holds validates against Foxglove's own published JSON
Schemas (the @foxglove/schemas npm package, checked with Ajv under Node), not only by name."""

from __future__ import annotations

import math

from protocol.features import FACIAL_FEATURES
from protocol.messages import StreamKind
from storage.recorder import PROTOCOL_CHANNELS, Recorder
from tests.strict_mcap import assert_strict_and_foxglove_valid

T0 = 1_765_600_000_000_000_000
MS = 1_000_000

FRAMES = {
    "robot_pose": (StreamKind.ROBOT_POSE, {"x": 1.5, "y": -2.0, "yaw": 3 * math.pi}),
    "participant_pose": (
        StreamKind.PARTICIPANT_POSE,
        {"x": 0, "y": 1, "yaw": -0.5, "head_yaw": 0.25},
    ),  # ints are numbers
    "pedestrians": (
        StreamKind.PEDESTRIANS,
        {
            "agents": [
                {"id": "ped-1", "x": 1.0, "y": 2.0, "yaw": 0.1},
                {"id": "ped-2", "x": -1, "y": 0, "yaw": -3.1},
            ]
        },
    ),
    "gaze": (StreamKind.GAZE, {"yaw": 0.2, "pitch": 0.0, "valid": True}),
    "face": (StreamKind.FACE, {"values": [0.5] * len(FACIAL_FEATURES)}),
    "map": (
        StreamKind.OCCUPANCY,
        {
            "resolution": 0.25,
            "width": 3,
            "height": 2,
            "origin": {"x": -1.0, "y": -0.5, "yaw": 0.3},
            "data": [0, 100, -1, 50, 0, 0],
        },
    ),
    "goal": (StreamKind.GOAL, {"x": 4.0, "y": 5.0}),
}


def test_every_foxglove_message_of_a_recording_validates_against_foxglove_schemas(tmp_path):
    path = tmp_path / "s.mcap"
    with Recorder(path, metadata={"session_id": "s"}) as rec:
        for name, (kind, _) in FRAMES.items():
            rec.add_stream(name, kind)
        for i in range(5):
            for name, (_, data) in FRAMES.items():
                at = T0 + i * 40 * MS
                rec.write_frame(name, seq=i, log_time=at + MS, publish_time=at, data=data)
        rec.write_log("task 1: behaviour nav_stack", log_time=T0)
        rec.write_log(
            "prompt p0001 timed out", log_time=T0 + 5 * MS, stamp=T0 + 3 * MS, warning=True
        )
        rec.write_clock(
            "world", log_time=T0, message={"offset": 5, "rtt": 10, "drift_ppm": 0.0, "at": T0}
        )
    channels = assert_strict_and_foxglove_valid(path)[str(path)]
    foxglove = {
        topic for topic, (name, _) in PROTOCOL_CHANNELS.items() if name.startswith("foxglove.")
    }
    assert foxglove == {
        "/foxglove/tf",
        "/foxglove/pedestrians",
        "/foxglove/occupancy",
        "/foxglove/log",
    }
    for topic in foxglove:  # each one checked, on real messages
        assert channels[topic]["foxglove"] and channels[topic]["count"] > 0, topic
    assert channels["/foxglove/tf"]["count"] == 10  # robot and participant, every 40 ms
