"""The tests' fixtures: real sean-together servers on loopback ports, each in its own process
(tests/servers.py), and a PostgreSQL cluster (tests/pg.py). Helpers live in named modules."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.servers import LiveServer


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
