"""Shared fixtures: a real sean-together server on a loopback port, in its own process."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from server.launcher import HTTPError, ServerProcess, free_port  # noqa: F401 - used by tests

# Every real-time wait in the tests is a multiple of this; raise it on a slow machine.
TIMEOUT_SCALE = float(os.environ.get("SEAN_TOGETHER_TEST_TIMEOUT_SCALE", "1"))
EXPERIMENTER_TOKEN = "test-experimenter-token"


def timeout(seconds: float) -> float:
    return seconds * TIMEOUT_SCALE


class LiveServer(ServerProcess):
    def __init__(
        self,
        data_dir: Path,
        *,
        time_scale: float,
        token: str | None = EXPERIMENTER_TOKEN,
        extra_env: dict | None = None,
    ):
        super().__init__(
            data_dir,
            time_scale=time_scale,
            token=token,
            extra_env=extra_env,
            timeout_scale=TIMEOUT_SCALE,
        )


@pytest.fixture
def server_factory(tmp_path):
    servers: list[LiveServer] = []

    def make(*, time_scale: float = 40.0, data_dir: Path | None = None, **kwargs) -> LiveServer:
        server = LiveServer(
            data_dir or tmp_path / f"data{len(servers)}", time_scale=time_scale, **kwargs
        )
        server.data_dir.mkdir(parents=True, exist_ok=True)
        servers.append(server)
        return server.start()

    yield make
    for server in servers:
        server.stop()


@pytest.fixture
def live_server(server_factory) -> LiveServer:
    """A real server whose clock runs 40 times faster: the first pause comes after 0.9 s."""
    return server_factory(time_scale=40.0)


@pytest.fixture(scope="session")
def postgres():
    from tests.pg import PostgresCluster

    cluster = PostgresCluster().start()
    yield cluster
    cluster.stop()


def ros_domain(slot: int) -> int:
    """A ROS_DOMAIN_ID of its own for each test that starts ROS (slot 0-9), and for each pytest
    worker (pytest -n): no two tests running at once share a DDS domain."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    return 20 + 10 * (index % 8) + slot
