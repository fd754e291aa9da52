"""The server as a child process: `sean-together serve` on a loopback port, and REST to it.

Used by the demo, the benchmarks and the tests: each runs the real server, as a lab would. This
module imports nothing of the server but its errors: the server runs in the child, and whoever
starts it talks to it over HTTP and the websocket like any other client.
"""

from __future__ import annotations

import json
import os
import socket
import ssl
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

from server.errors import ServerError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class HTTPError(ServerError):
    """The server answered a request with an error status; `body` is its JSON, else its bytes."""

    def __init__(self, status: int, body):
        self.status, self.body = status, body
        super().__init__(f"HTTP {status}: {body}")


class ServerDidNotStart(ServerError):
    """The child exited, or did not answer its health check in time; the message holds its log."""


class ServerProcess:
    """`sean-together serve` in a subprocess, on 127.0.0.1."""

    def __init__(
        self,
        data_dir: Path,
        *,
        time_scale: float,
        token: str | None,
        extra_env: dict | None = None,
        timeout_scale: float = 1.0,
        log_level: str = "warning",
        port: int | None = None,
        tls: tuple[Path, Path] | None = None,
        ca: Path | None = None,
    ):
        """`tls`: (certificate, key) to serve HTTPS and WSS with (`serve --tls-cert --tls-key`);
        `ca`: the authority this process's own requests verify the certificate against."""
        self.timeout_scale = timeout_scale
        self.log_level = log_level
        self.data_dir = data_dir
        self.time_scale = time_scale
        self.token = token
        self.extra_env = extra_env or {}
        self.port = port or free_port()
        self.tls = tls
        self.context = ssl.create_default_context(cafile=str(ca)) if ca is not None else None
        secure = "s" if tls else ""
        self.base_url = f"http{secure}://127.0.0.1:{self.port}"
        self.ws_url = f"ws{secure}://127.0.0.1:{self.port}/ws"
        self.proc: subprocess.Popen | None = None
        self.log_path = data_dir / "server.log"

    def start(self) -> ServerProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEAN_TOGETHER_")}
        if self.token:
            env["SEAN_TOGETHER_EXPERIMENTER_TOKEN"] = self.token
        env.update(self.extra_env)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server.cli",
                "serve",
                "--port",
                str(self.port),
                "--data-dir",
                str(self.data_dir),
                "--time-scale",
                str(self.time_scale),
                "--log-level",
                self.log_level,
                *(
                    ()
                    if self.tls is None
                    else ("--tls-cert", str(self.tls[0]), "--tls-key", str(self.tls[1]))
                ),
            ],
            env=env,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 20 * self.timeout_scale
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.stop()  # closes its log
                raise ServerDidNotStart(f"server exited: {self.log()}")
            try:
                self.api("GET", "/api/health", auth=False)
                return self
            except (OSError, HTTPError):  # refused, reset, or no reply within the timeout
                time.sleep(0.05)
        self.stop()  # not answering in time: it must not go on writing into the data folder
        raise ServerDidNotStart(f"server did not start: {self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def api(
        self,
        method: str,
        path: str,
        json_body=None,
        *,
        auth: bool | str = True,
        raw: bool = False,
        text_body: str | None = None,
    ):
        headers = {}
        data = None
        if json_body is not None:
            data = json.dumps(json_body).encode()
            headers["Content-Type"] = "application/json"
        elif text_body is not None:
            data = text_body.encode()
            headers["Content-Type"] = "text/plain"
        elif method == "POST":
            data = b""
        token = auth if isinstance(auth, str) else (self.token if auth else None)
        if token:
            headers["Authorization"] = f"Bearer {token}"
        request = urllib.request.Request(
            self.base_url + path, data=data, method=method, headers=headers
        )
        try:
            with urllib.request.urlopen(
                request, timeout=10 * self.timeout_scale, context=self.context
            ) as response:
                body = response.read()
                return body if raw else json.loads(body)
        except urllib.error.HTTPError as exc:
            body = exc.read()
            try:
                body = json.loads(body)
            except ValueError:
                pass
            raise HTTPError(exc.code, body) from None

    def kill(self) -> None:
        """SIGKILL: what a crash looks like."""
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10 * self.timeout_scale)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "_log", None):
            self._log.close()
