"""What the ROS 2 tests share: an environment that keeps DDS on this machine, in a domain of its
own, and the JSON-lines logs the test nodes (tests/ros_nodes) and the adapter write."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from tests.timeouts import timeout

ROOT = Path(__file__).resolve().parent.parent


def ros_domain(slot: int) -> int:
    """A ROS_DOMAIN_ID of its own for each test that starts ROS (slot 0-9), and for each pytest
    worker (pytest -n): no two tests running at once share a DDS domain."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    return 20 + 10 * (index % 8) + slot


def ros_env(tmp_path: Path, slot: int) -> dict:
    """The environment of a process that starts ROS: LOCALHOST discovery, the domain of `slot`
    (`ros_domain`), logs under tmp_path, this checkout importable."""
    env = dict(os.environ)
    env.update(
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_DOMAIN_ID=str(ros_domain(slot)),
        ROS_LOG_DIR=str(tmp_path / "roslog"),
        PYTHONPATH=str(ROOT),
        RCUTILS_LOGGING_BUFFERED_STREAM="0",
    )
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


def read_jsonl(path: Path) -> list[dict]:
    """Every record a node has logged so far (none before the file exists)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def wait_for(predicate, seconds: float, what: str) -> None:
    deadline = time.monotonic() + timeout(seconds)
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} within {seconds} s")
        time.sleep(0.05)
