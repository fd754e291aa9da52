"""`sean-together demo`, the README's main job: a complete simulated session end to end."""

from __future__ import annotations

import re
import subprocess
import sys

from mcap.reader import make_reader

from tests.timeouts import timeout


def test_the_demo_completes_a_session_and_leaves_a_database_and_a_recording(tmp_path):
    data = tmp_path / "demo"
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "demo", "--data-dir", str(data), "--time-scale", "40"],
        capture_output=True,
        text=True,
        timeout=timeout(300),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.search(
        r"^console:  http://127\.0\.0\.1:\d+/console/#session/se_\w+$", out.stdout, re.M
    ), out.stdout
    done = re.search(
        r"session ended \(completed\); 4 tasks.*?(\d+)/(\d+) prompts answered", out.stdout
    )
    assert done and done.group(1) == done.group(2) != "0", out.stdout
    assert (data / "sean-together.db").stat().st_size > 0
    recording = re.search(r"^recording: (.+\.mcap)$", out.stdout, re.M).group(1)
    with open(recording, "rb") as handle:
        summary = make_reader(handle).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert {"/world/robot_pose", "/world/face", "/protocol/prompts", "/foxglove/tf"} <= topics
