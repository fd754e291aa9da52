"""Run the independent MCAP reader (TypeScript @mcap/core under Node) on a file."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from tests.timeouts import timeout

SCRIPT = Path(__file__).resolve().parent / "node" / "read_mcap.mjs"


def read_with_node(path: Path) -> dict:
    out = subprocess.run(
        ["node", str(SCRIPT), str(path)], capture_output=True, text=True, timeout=timeout(120)
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def python_counts(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader

    with open(path, "rb") as handle:
        counts: dict[str, int] = {}
        for _, channel, _ in make_reader(handle).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        return counts


def assert_node_reads_it_all(path: Path) -> dict:
    """Every message present (the same per channel as the Python reader finds), every channel
    with its schema, valid JSON, and log_time non-decreasing per channel in file order."""
    result = read_with_node(path)
    indexed, streamed = result["indexed"], result["streamed"]
    assert streamed["footer"] and streamed["done"], "the file is not complete"
    counts = python_counts(path)
    assert {t: c["count"] for t, c in indexed["channels"].items() if c["count"]} == counts
    # The summary may leave out channels without messages, or list them with 0.
    assert {t: n for t, n in indexed["statistics"]["channelMessageCounts"].items() if n} == counts
    for topic, channel in indexed["channels"].items():
        assert channel["schemaEncoding"] == "jsonschema" and channel["schemaName"], topic
        assert channel["messageEncoding"] == "json" and channel["badJson"] == 0, topic
    for topic, entry in streamed["perChannel"].items():
        assert entry["logTimeNonDecreasing"], topic
        assert entry["count"] == counts[topic], topic
    return result
