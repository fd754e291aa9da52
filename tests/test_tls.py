"""`sean-together serve --tls-cert/--tls-key`: the phone page in a secure context on a lab network.

The certificates are made here with openssl the way docs/console.md tells a lab to ("Phones on
the lab network"): a lab CA, and a server certificate it signs for the laptop's name. Chromium
trusts the server's key by its SPKI hash (`--ignore-certificate-errors-spki-list`, what a phone
that installed the lab CA does by the CA), and resolves the lab name `lab.test` to 127.0.0.1, so
all traffic stays on loopback while the page's origin is not loopback: over plain HTTP it is not
a secure context (no wake lock), over HTTPS it is.
"""

from __future__ import annotations

import base64
import hashlib
import subprocess
from pathlib import Path

import pytest
from playwright.sync_api import expect

from server.process import ServerProcess, free_port
from tests.browser import chromium
from tests.test_phone_browser import PHONE, SCREEN_LOG
from tests.timeouts import TIMEOUT_SCALE

SCALE = TIMEOUT_SCALE
TOKEN = "tls-test-token"
LAB_HOST = "lab.test"


def openssl(*args: str, cwd: Path) -> bytes:
    return subprocess.run(
        ["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30 * SCALE
    ).stdout


def make_lab_certificates(where: Path) -> tuple[Path, Path, Path]:
    """A lab CA and a server certificate signed by it (docs/console.md, the same commands)."""
    openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-keyout",
        "lab-ca.key",
        "-out",
        "lab-ca.crt",
        "-days",
        "825",
        "-subj",
        "/CN=Robot lab CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=where,
    )
    openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-keyout",
        "server.key",
        "-out",
        "server.csr",
        "-subj",
        f"/CN={LAB_HOST}",
        cwd=where,
    )
    (where / "server.ext").write_text(
        f"subjectAltName=DNS:{LAB_HOST},IP:127.0.0.1\nextendedKeyUsage=serverAuth\n"
        "basicConstraints=CA:FALSE\n"
    )
    openssl(
        "x509",
        "-req",
        "-in",
        "server.csr",
        "-CA",
        "lab-ca.crt",
        "-CAkey",
        "lab-ca.key",
        "-CAcreateserial",
        "-out",
        "server.crt",
        "-days",
        "825",
        "-extfile",
        "server.ext",
        cwd=where,
    )
    return where / "lab-ca.crt", where / "server.crt", where / "server.key"


def spki_hash(cert: Path) -> str:
    public = openssl("x509", "-in", str(cert), "-noout", "-pubkey", cwd=cert.parent)
    der = subprocess.run(
        ["openssl", "pkey", "-pubin", "-outform", "der"],
        input=public,
        check=True,
        capture_output=True,
    ).stdout
    return base64.b64encode(hashlib.sha256(der).digest()).decode()


def tls_server(tmp_path: Path, cert: Path, key: Path, ca: Path) -> ServerProcess:
    """The real server on HTTPS/WSS (`serve --tls-cert --tls-key`); its REST client verifies the
    chain and the name against the lab's CA (127.0.0.1 is in the certificate too: the name is
    checked, the traffic stays local)."""
    port = free_port()
    data = tmp_path / "data"
    data.mkdir(parents=True)
    return ServerProcess(
        data,
        time_scale=40,
        token=TOKEN,
        extra_env={"SEAN_TOGETHER_PUBLIC_URL": f"https://{LAB_HOST}:{port}"},
        timeout_scale=SCALE,
        port=port,
        tls=(cert, key),
        ca=ca,
    ).start()


@pytest.fixture
def certificates(tmp_path):
    return make_lab_certificates(tmp_path)


def test_serve_refuses_half_a_tls_configuration(tmp_path, certificates, capsys):
    from server.cli import main

    _ca, cert, _key = certificates
    for args, message in (
        (["--tls-cert", str(cert)], "go together"),
        (["--tls-cert", str(cert), "--tls-key", str(tmp_path / "nope.key")], "no such file"),
    ):
        assert main(["serve", "--data-dir", str(tmp_path / "data"), *args]) == 2
        assert message in capsys.readouterr().err


def test_the_phone_page_over_https_is_a_secure_context_and_holds_the_wake_lock(
    tmp_path, certificates, live_server
):
    ca, cert, key = certificates
    server = tls_server(tmp_path, cert, key, ca)
    try:
        session = server.api("POST", "/api/sessions", {"mode": "real", "participant_code": "P21"})
        creds = server.api("GET", f"/api/sessions/{session['id']}/credentials")
        assert creds["join_url"].startswith(f"https://{LAB_HOST}:{server.port}/m/#t=")

        trust = (
            f"--ignore-certificate-errors-spki-list={spki_hash(cert)}",
            f"--host-resolver-rules=MAP {LAB_HOST} 127.0.0.1",
        )
        with chromium(10_000 * SCALE, trust) as browser:
            context = browser.new_context(**PHONE)
            page = context.new_page()
            page.add_init_script(SCREEN_LOG)
            sockets = []
            page.on("websocket", lambda ws: sockets.append(ws.url))
            page.goto(creds["join_url"])
            expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
            assert page.evaluate("window.isSecureContext") is True
            assert sockets == [f"wss://{LAB_HOST}:{server.port}/ws"]
            expect(page.locator("#participant")).to_have_text("P21")

            # The wake lock is asked for after the first tap, and granted.
            assert page.evaluate("window.__wakeLocks") == []
            page.get_by_role("button", name="Tap when you are ready").tap()
            page.wait_for_function(
                "window.__wakeLocks.length === 1 && window.__wakeLocks[0].outcome === 'granted'"
            )
            expect(page.locator("#ready-done")).to_contain_text("its screen stays on")

            # The same page over plain HTTP on a lab address: no secure context, no wake lock;
            # the page says to keep the screen on by other means (docs/console.md).
            plain = live_server.api(
                "POST", "/api/sessions", {"mode": "real", "participant_code": "P22"}
            )
            token = live_server.api("GET", f"/api/sessions/{plain['id']}/credentials")[
                "phone_token"
            ]
            port = live_server.base_url.rsplit(":", 1)[1]
            page = context.new_page()
            page.goto(f"http://{LAB_HOST}:{port}/m/#t={token}")
            expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
            assert page.evaluate("window.isSecureContext") is False
            assert page.evaluate("'wakeLock' in navigator") is False
            page.get_by_role("button", name="Tap when you are ready").tap()
            expect(page.locator("#ready-done")).to_contain_text("Keep its screen on")
            context.close()
    finally:
        server.stop()
