"""`sean-together ros-adapter`: run the adapter against a session (see its README.md)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

TOKEN_ENV = "SEAN_TOGETHER_ROBOT_TOKEN"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server",
        default="http://127.0.0.1:8000",
        help="the server's URL (http://HOST:PORT or ws://HOST:PORT/ws)",
    )
    parser.add_argument(
        "--token",
        help=f"the session's robot token (or ${TOKEN_ENV}; or "
        "--session with SEAN_TOGETHER_EXPERIMENTER_TOKEN to fetch it)",
    )
    parser.add_argument("--session", help="the session id, to fetch the robot token")
    parser.add_argument(
        "--params",
        type=Path,
        default=None,
        help="a parameters file (TOML) over the defaults (--print-params)",
    )
    parser.add_argument(
        "--study",
        default=None,
        metavar="FILE",
        help="the session's study file ('default': the paper's): refuse to "
        "start if one of its behaviours has no execution in the parameters",
    )
    parser.add_argument(
        "--event-log",
        type=Path,
        default=None,
        help="append what the adapter hears and does, as JSON lines",
    )
    parser.add_argument(
        "--keep-running",
        action="store_true",
        help="stay connected after the session ends (until interrupted)",
    )
    parser.add_argument(
        "--print-params", action="store_true", help="print the default parameters file and exit"
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def _fetch_robot_token(server: str, session: str, experimenter: str) -> str:
    if "://" not in server:
        server = "http://" + server
    parts = urllib.parse.urlsplit(server)
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    base = urllib.parse.urlunsplit(
        (scheme, parts.netloc, parts.path.rstrip("/").removesuffix("/ws"), "", "")
    )
    url = f"{base}/api/sessions/{urllib.parse.quote(session, safe='')}/credentials"
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {experimenter}"})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(request, timeout=10) as response:
            credentials = json.loads(response.read())
    except urllib.error.HTTPError as exc:
        raise SystemExit(f"error: credentials for session {session}: HTTP {exc.code}") from None
    except (urllib.error.URLError, OSError) as exc:
        raise SystemExit(f"error: cannot reach {url}: {exc}") from None
    if "robot_token" not in credentials:
        raise SystemExit("error: this server gives no robot token (it predates the robot role)")
    return credentials["robot_token"]


def run(args: argparse.Namespace) -> int:
    from clients.ros_adapter.params import ParamsError, default_text, load_params

    if args.print_params:
        print(default_text(), end="")
        return 0
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.study is not None:
        from clients.ros_adapter.executor import UnknownBehaviours, check_behaviours
        from protocol.errors import StudyError
        from protocol.study import load_study_text, parse_study

        try:
            text, source = load_study_text(args.study)
            check_behaviours(params, list(parse_study(text, source=source).behaviours))
        except (StudyError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except UnknownBehaviours as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    token = args.token or os.environ.get(TOKEN_ENV)
    if token is None:
        experimenter = os.environ.get("SEAN_TOGETHER_EXPERIMENTER_TOKEN")
        if not args.session or not experimenter:
            print(
                f"error: pass --token (or set {TOKEN_ENV}), or --session with "
                "SEAN_TOGETHER_EXPERIMENTER_TOKEN set",
                file=sys.stderr,
            )
            return 2
        token = _fetch_robot_token(args.server, args.session, experimenter)

    from clients.ros_adapter.adapter import Adapter, AdapterError

    try:
        adapter = Adapter(
            args.server,
            token,
            params,
            event_log=args.event_log,
            stop_after_session=not args.keep_running,
        )
        result = asyncio.run(adapter.run())
    except AdapterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(
            f"stopped ({result.stop_reason}); session ended: {result.session_ended or '-'}; "
            f"tasks {result.tasks_started}, "
            f"goals reached {result.goals_reached}, pauses {result.pauses}; faults "
            f"{len(result.faults)}; frames sent {result.frames_sent}"
        )
    return 0 if not result.faults else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clients.ros_adapter", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))
