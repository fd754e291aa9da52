"""The event loop's watch (server/loopwatch.py): a loop held by blocking code is counted, logged
with what held it and for how long; a loop that turns is never reported; the health endpoint
shows the count."""

from __future__ import annotations

import asyncio
import logging
import time

from server.loopwatch import LoopWatch
from tests.inproc import running_app
from tests.timeouts import timeout


def blocks_the_loop(seconds: float) -> None:
    time.sleep(seconds)  # what a synchronous disk or database call on the loop does


async def watched(body, **kwargs) -> LoopWatch:
    watch = LoopWatch(asyncio.get_running_loop(), **kwargs)
    watch.start()
    try:
        await body(watch)
    finally:
        watch.stop()
    return watch


def test_a_blocked_loop_is_counted_and_logged_with_what_held_it(caplog):
    async def body(watch: LoopWatch):
        await asyncio.sleep(0.1)
        blocks_the_loop(0.4)
        deadline = time.monotonic() + timeout(5)
        while watch.stats().longest_ms == 0:  # until the watch has seen the loop turn again
            assert time.monotonic() < deadline, "the stall was never seen to end"
            await asyncio.sleep(0.01)

    with caplog.at_level(logging.WARNING, logger="sean_together.loop"):
        watch = asyncio.run(watched(body, threshold_s=0.1, period_s=0.01))
    stats = watch.stats()
    # At least this stall (a loaded machine may add one of its own, "held up").
    assert stats.stalls >= 1 and 300 <= stats.longest_ms < 2000, stats
    said = [r.getMessage() for r in caplog.records]
    assert any("blocked for" in m and "blocks_the_loop" in m for m in said), said
    assert any("turns again after" in m for m in said), said


def test_a_loop_that_turns_is_never_reported(caplog):
    async def body(watch: LoopWatch):
        for _ in range(30):  # busy, but never for long
            t = time.monotonic()
            while time.monotonic() - t < 0.005:
                pass
            await asyncio.sleep(0.005)

    with caplog.at_level(logging.WARNING, logger="sean_together.loop"):
        watch = asyncio.run(watched(body, threshold_s=0.25, period_s=0.01))
    assert watch.stats().stalls == 0 and watch.stats().longest_ms == 0
    assert caplog.records == []


def test_health_counts_the_stalls(tmp_path):
    with running_app(tmp_path / "data") as app:
        health = app.api("GET", "/api/health", token=None)
        assert health["loop"] == {"stalls": 0, "longest_ms": 0.0}
