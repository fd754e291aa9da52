"""Check every message of recordings under Node (tests/node/check_messages.mjs): strict JSON
everywhere, and every `foxglove.*` message valid against the published @foxglove/schemas."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from tests.timeouts import timeout

SCRIPT = Path(__file__).resolve().parent / "node" / "check_messages.mjs"


def check_messages(*paths: Path) -> dict[str, dict[str, dict]]:
    """Per file, per topic: schemaName, count, badJson, foxglove (validated), invalid, errors."""
    out = subprocess.run(
        ["node", str(SCRIPT), *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=timeout(120),
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def assert_strict_and_foxglove_valid(*paths: Path) -> dict[str, dict[str, dict]]:
    files = check_messages(*paths)
    for path, channels in files.items():
        for topic, entry in channels.items():
            assert entry["badJson"] == 0, (path, topic, entry)
            if entry["schemaName"].startswith("foxglove."):
                assert entry["foxglove"], f"{topic}: no {entry['schemaName']} in @foxglove/schemas"
                assert entry["invalid"] == 0, (path, topic, entry["errors"])
    return files
