"""The REST API fuzzed from its own OpenAPI document: schemathesis generates requests from a live
server's /openapi.json (with the experimenter token) and checks that no response is a 5xx and
every documented response matches its schema. Its coverage phase sends each parameter's
boundaries; the fuzzing and stateful phases random and linked requests.

`SEAN_TOGETHER_REST_FUZZ_EXAMPLES` sets the examples per operation (5 here, more in `make fuzz`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.timeouts import timeout

EXAMPLES = int(os.environ.get("SEAN_TOGETHER_REST_FUZZ_EXAMPLES", "5"))
SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")


def test_no_5xx_and_schema_conformant_responses_on_every_operation(server_factory, tmp_path):
    server = server_factory(time_scale=40.0)
    assert SCHEMATHESIS.exists(), "schemathesis is missing: make test installs the test extra"
    out = subprocess.run(
        [
            str(SCHEMATHESIS),
            "run",
            f"{server.base_url}/openapi.json",
            "--header",
            f"Authorization: Bearer {server.token}",
            "--max-examples",
            str(EXAMPLES),
            "--checks",
            "not_a_server_error,response_schema_conformance",
            "--no-color",
            "--request-timeout",
            str(timeout(30)),
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=timeout(600),
        env={**os.environ, "NO_COLOR": "1"},
    )
    report = out.stdout + out.stderr
    assert out.returncode == 0, report[-6000:]
    assert "Tested: " in report and " passed" in report, report[-3000:]
    tested = int(report.split("Tested: ")[1].split()[0])
    assert tested >= 20, report[-3000:]  # every operation, not a handful
    log = server.log_path.read_text(errors="replace")
    assert "Traceback" not in log, log[-4000:]
