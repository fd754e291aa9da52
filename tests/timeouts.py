"""Every real-time wait in the tests is a multiple of one constant, which an environment variable
scales on a slow machine (as `websockets`' own test suite does)."""

from __future__ import annotations

import os

TIMEOUT_SCALE = float(os.environ.get("SEAN_TOGETHER_TEST_TIMEOUT_SCALE", "1"))


def timeout(seconds: float) -> float:
    return seconds * TIMEOUT_SCALE
