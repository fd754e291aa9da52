"""Fixed VR-shaped frames for load: one 60 Hz step of what a VR world sends, for the benchmarks.

Unlike `world`, nothing here moves: the values are constant, so a benchmark measures the path of a
frame through the server, not the simulation.
"""

from __future__ import annotations

from typing import Any

# (stream name, stream kind) of a VR world: robot, participant, pedestrians, gaze, face.
STREAMS = [
    ("robot_pose", "robot_pose"),
    ("participant_pose", "participant_pose"),
    ("pedestrians", "pedestrians"),
    ("gaze", "gaze"),
    ("face", "face"),
]
TICK_NS = 16_666_667  # one 60 Hz step of simulated time


def tick_frames(seqs: dict[str, int], t: int) -> list[dict[str, Any]]:
    """One 60 Hz step of a VR session at time `t` (ns): 6 frames (gaze at 120 Hz); `seqs` holds
    each stream's next sequence number and is advanced."""
    frames: list[dict[str, Any]] = []

    def add(stream: str, data: dict[str, Any]) -> None:
        frames.append({"stream": stream, "seq": seqs[stream], "t": t, "data": data})
        seqs[stream] += 1

    add("robot_pose", {"x": 1.25, "y": 3.5, "yaw": 0.3})
    add("participant_pose", {"x": 0.5, "y": 3.0, "yaw": 0.2, "head_yaw": 0.4})
    add(
        "pedestrians",
        {"agents": [{"id": f"p{i}", "x": i * 1.5, "y": 2.0, "yaw": 0.1} for i in range(5)]},
    )
    add("gaze", {"yaw": 0.31, "pitch": -0.05, "valid": True})
    add("gaze", {"yaw": 0.32, "pitch": -0.04, "valid": True})
    add("face", {"values": [round(0.01 * i, 3) for i in range(73)]})
    return frames
