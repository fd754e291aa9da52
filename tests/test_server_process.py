"""The tests' and benchmarks' server process (server/process.py): one that does not come up
in time is stopped, so that it cannot go on writing into a data folder that a retry (or the
next test) starts afresh."""

from __future__ import annotations

import pytest

from server.process import ServerDidNotStart, ServerProcess


def test_a_server_that_does_not_answer_in_time_is_stopped(tmp_path):
    server = ServerProcess(tmp_path, time_scale=1.0, token=None, timeout_scale=0.001)  # 20 ms
    with pytest.raises(ServerDidNotStart, match="did not start"):
        server.start()  # a Python process does not import the server in 20 ms
    assert server.proc is not None
    assert server.proc.poll() is not None  # gone, not left running
