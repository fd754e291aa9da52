"""Installed from a wheel, outside the checkout, the server serves its pages.

The wheel is built from the checkout's files (tracked and new, as `git` lists them) in a copy, so
the build leaves nothing in the worktree. It is installed into a fresh virtualenv with pip's
ordinary resolver: the project only from the wheel, its dependencies from a view of the test
environment's site-packages (symlinks, without this project's own editable install), so nothing
is downloaded. Then `sean-together serve` from that virtualenv, run from a directory outside the
checkout, must answer the console, the phone page, their assets and the OpenAPI page, and, with
`--model`, run its live prediction process (`python -m server.prediction_worker`, from the wheel).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
import time
import urllib.error
import urllib.request
from pathlib import Path

from playwright.sync_api import expect

from server.process import free_port
from storage.synthetic import synthetic_live_model
from tests.browser import chromium
from tests.timeouts import TIMEOUT_SCALE

ROOT = Path(__file__).resolve().parent.parent
SCALE = TIMEOUT_SCALE
TOKEN = "wheel-test-token"


def _run(*args, cwd: Path, env: dict | None = None) -> None:
    subprocess.run(
        args, cwd=cwd, env=env, check=True, capture_output=True, text=True, timeout=120 * SCALE
    )


def _copy_sources(dest: Path) -> None:
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        check=True,
        capture_output=True,
    ).stdout
    for name in filter(None, listed.decode().split("\0")):
        source = ROOT / name
        if source.is_file() and not source.is_symlink():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / name)


def _dependency_view(dest: Path) -> None:
    """This environment's packages, minus the project itself (its editable install)."""
    dest.mkdir()
    for entry in Path(sysconfig.get_paths()["purelib"]).iterdir():
        name = entry.name
        if name.startswith(("sean_together", "__editable__")) or name.endswith(".pth"):
            continue
        (dest / name).symlink_to(entry)


def _get(url: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(url, timeout=10 * SCALE) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode(errors="replace")


def test_the_installed_wheel_serves_the_console_the_phone_page_and_the_openapi_page(tmp_path):
    source, dist = tmp_path / "source", tmp_path / "dist"
    _copy_sources(source)
    _run(
        sys.executable,
        "-m",
        "pip",
        "wheel",
        "--quiet",
        "--no-deps",
        "--no-build-isolation",
        "--no-index",
        "--wheel-dir",
        str(dist),
        str(source),
        cwd=tmp_path,
    )
    wheel = next(dist.glob("sean_together-*.whl"))

    venv = tmp_path / "venv"
    _dependency_view(tmp_path / "deps")
    _run(sys._base_executable, "-m", "venv", "--without-pip", str(venv), cwd=tmp_path)
    purelib = subprocess.run(
        [
            venv / "bin" / "python",
            "-c",
            "import sysconfig; print(sysconfig.get_paths()['purelib'])",
        ],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(purelib, "_dependencies.pth").write_text(f"{tmp_path / 'deps'}\n")
    _run(
        sys.executable,
        "-m",
        "pip",
        "--python",
        str(venv / "bin" / "python"),
        "install",
        "--quiet",
        "--no-index",
        str(wheel),
        cwd=tmp_path,
    )

    elsewhere = tmp_path / "lab"
    elsewhere.mkdir()
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith("SEAN_TOGETHER_") and k not in ("PYTHONPATH", "VIRTUAL_ENV")
    }
    where = subprocess.run(
        [venv / "bin" / "python", "-c", "import server; print(server.__file__)"],
        cwd=elsewhere,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    assert Path(where).is_relative_to(purelib), where  # the project comes from the wheel alone

    model = synthetic_live_model(tmp_path / "model", trees=2)
    port = free_port()
    env["SEAN_TOGETHER_EXPERIMENTER_TOKEN"] = TOKEN
    with open(tmp_path / "server.log", "wb") as log:  # the child keeps its own descriptor
        server = subprocess.Popen(
            [
                venv / "bin" / "sean-together",
                "serve",
                "--port",
                str(port),
                "--data-dir",
                str(elsewhere / "data"),
                "--model",
                str(model),
                "--log-level",
                "warning",
            ],
            cwd=elsewhere,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60 * SCALE  # the model read in both processes first
        while _get_or_none(f"{base}/api/health") is None:
            assert server.poll() is None, (tmp_path / "server.log").read_text()
            assert time.monotonic() < deadline, "the installed server did not start"
            time.sleep(0.05)

        status, console = _get(f"{base}/console/")
        assert status == 200 and "Experimenter log-in" in console
        status, phone = _get(f"{base}/m/")
        assert status == 200 and "Tap when you are ready" in phone
        for page, html in (("console", console), ("m", phone)):
            for asset in re.findall(r'(?:src|href)="([\w.-]+\.(?:js|css))"', html):
                status, text = _get(f"{base}/{page}/{asset}")
                assert status == 200 and text.strip(), (page, asset, status)
        status, docs = _get(f"{base}/docs")
        assert status == 200 and "swagger-ui" in docs.lower()
        status, schema = _get(f"{base}/openapi.json")
        assert status == 200 and '"/api/sessions"' in schema

        # In a browser, every module the console imports is there: it reaches its log-in form.
        with chromium(10_000 * SCALE) as browser:
            page = browser.new_page()
            failed = []
            page.on("response", lambda r: failed.append(r.url) if r.status >= 400 else None)
            page.goto(f"{base}/console/")
            expect(page.get_by_role("heading", name="Experimenter log-in")).to_be_visible()
            page.goto(f"{base}/m/")
            expect(page.get_by_text("This link is not valid")).to_be_visible()
            assert failed == []

        # `serve --model` answers only once its prediction process has read the model: the
        # process runs, from the wheel, and said nothing wrong.
        children = [
            Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            for task in Path(f"/proc/{server.pid}/task").iterdir()
            for pid in (task / "children").read_text().split()
        ]
        assert [c for c in children if b"server.prediction_worker" in c], children
        log_text = (tmp_path / "server.log").read_text()
        assert "prediction" not in log_text.lower(), log_text
    finally:
        server.terminate()
        server.wait(timeout=10)


def _get_or_none(url: str):
    try:
        return _get(url)
    except (urllib.error.URLError, ConnectionError):
        return None
