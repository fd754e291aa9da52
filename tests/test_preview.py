"""`sean-together protocol preview`: the paper's protocol, as JSON lines other tools read."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def preview(*args: str) -> list[dict]:
    out = subprocess.run(
        [sys.executable, "-m", "server.cli", "protocol", "preview", "--json", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return [json.loads(line) for line in out.stdout.splitlines()]


@pytest.mark.parametrize("seed", [0, 1, 2, 12345])
def test_preview_shows_the_papers_protocol_for_any_seed(seed):
    rows = preview("--seed", str(seed))
    behaviours = [r for r in rows if r["kind"] == "behaviour"]
    pauses = [r for r in rows if r["kind"] == "pause"]
    assert behaviours[0] == {"t": 0.0, "kind": "behaviour", "behaviour": "nav_stack", "wall": 0.0}
    for prev, cur in zip(behaviours, behaviours[1:]):
        assert cur["t"] - prev["t"] == (40.0 if prev["behaviour"] == "nav_stack" else 20.0)
        if prev["behaviour"] == "nav_stack":
            assert cur["behaviour"] in ("spinning", "wrong_way")
        else:
            assert cur["behaviour"] == "nav_stack"
    for p in pauses:
        assert set(p) >= {"t", "kind", "phase", "switch_at", "from", "to"}
        offset = p["switch_at"] - p["t"] if p["phase"] == "before" else p["t"] - p["switch_at"]
        assert offset == (4.0 if p["phase"] == "before" else 8.0)
    assert [r["t"] for r in rows] == sorted(r["t"] for r in rows)
    assert rows[-1]["kind"] == "task_end" and rows[-1]["reason"] == "time_limit"
    assert rows[-1]["t"] == 240.0


def test_preview_answer_delay_moves_wall_time_but_not_the_schedule():
    fast = preview("--seed", "5")
    slow = preview("--seed", "5", "--answer-delay", "7.5")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall"} for r in rows]
    assert strip(fast) == strip(slow)
    n_prompts = sum(r["kind"] == "pause" for r in slow)
    assert slow[-1]["wall"] == 240.0 + 7.5 * n_prompts


def test_preview_task_duration_ends_the_task_at_the_goal():
    rows = preview("--seed", "1", "--task-duration", "50")
    assert rows[-1] == {"t": 50.0, "kind": "task_end", "reason": "goal_reached", "wall": 50.0}
    assert [r["phase"] for r in rows if r["kind"] == "pause"] == ["before", "after"]
