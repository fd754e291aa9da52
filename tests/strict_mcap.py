"""Check every message of a recording under Node: strict JSON everywhere, and every `foxglove.*`
message valid against the published @foxglove/schemas JSON Schemas (tests/node/check_messages.mjs)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from tests.conftest import timeout

SCRIPT = Path(__file__).resolve().parent / "node" / "check_messages.mjs"


def check_messages(path: Path) -> dict[str, dict]:
    """Per topic: schemaName, count, badJson, foxglove (validated), invalid, errors."""
    out = subprocess.run(["node", str(SCRIPT), str(path)], capture_output=True, text=True,
                         timeout=timeout(120))
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def assert_strict_and_foxglove_valid(path: Path) -> dict[str, dict]:
    channels = check_messages(path)
    for topic, entry in channels.items():
        assert entry["badJson"] == 0, (topic, entry)
        if entry["schemaName"].startswith("foxglove."):
            assert entry["foxglove"], f"{topic}: no {entry['schemaName']} in @foxglove/schemas"
            assert entry["invalid"] == 0, (topic, entry["errors"])
    return channels
