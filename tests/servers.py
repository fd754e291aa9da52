"""The real server the tests run: `sean-together serve` in its own process on a loopback port
(server/process.py), with the tests' experimenter token and timeout scale. The fixtures that
start and stop them are in conftest.py (`server_factory`, `live_server`)."""

from __future__ import annotations

from pathlib import Path

from server.process import ServerProcess
from tests.timeouts import TIMEOUT_SCALE

EXPERIMENTER_TOKEN = "test-experimenter-token"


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
