"""The `sean-together` command: `serve`, and the commands of the other packages, assembled.

Each package owns its commands (`protocol.cli`: study, protocol; `storage.cli`: doctor, train,
export, baseline; the simulator: simulate, demo; the ROS adapter: ros-adapter); this module runs
the server and puts them under one parser.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from protocol.errors import StudyError


def _settings(args: argparse.Namespace):
    from server.settings import Settings

    overrides = {}
    if getattr(args, "data_dir", None):
        overrides["data_dir"] = args.data_dir
    if getattr(args, "time_scale", None):
        overrides["time_scale"] = args.time_scale
    if getattr(args, "model", None):
        overrides["model"] = args.model
    return Settings(**overrides)


def _client_fault_without_traceback(record: logging.LogRecord) -> bool:
    """uvicorn logs a text frame that is not UTF-8 (a client's fault, closed with 1007) with a
    traceback; one warning line says it all, and a traceback in the log means a server fault."""
    if record.exc_info and record.getMessage().startswith("Invalid UTF-8"):
        record.exc_info, record.exc_text, record.levelno, record.levelname = (
            None,
            None,
            logging.WARNING,
            "WARNING",
        )
    return True


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app

    if (args.tls_cert is None) != (args.tls_key is None):
        print("error: --tls-cert and --tls-key go together", file=sys.stderr)
        return 2
    for path in (args.tls_cert, args.tls_key):
        if path is not None and not path.is_file():
            print(f"error: no such file: {path}", file=sys.stderr)
            return 2
    settings = _settings(args)
    tls = (
        {}
        if args.tls_cert is None
        else {"ssl_certfile": str(args.tls_cert), "ssl_keyfile": str(args.tls_key)}
    )
    if settings.model is not None:  # fail at start, not at the first session (and read it once)
        from server.prediction import ModelError, cached_model

        try:
            cached_model(settings.model)
        except ModelError as exc:
            print(f"error: --model: {exc}", file=sys.stderr)
            return 2
    config = uvicorn.Config(
        create_app(settings),
        host=args.host,
        port=args.port,
        ws="websockets-sansio",  # its send awaits nothing bound to a task (server/ws.py push)
        ws_max_size=8 * 1024 * 1024,
        # No permessage-deflate: a lab's clients are on its own network, and compressing every
        # frame batch and push costs the loop CPU and latency (docs/timing.md, "Fifth pass").
        ws_per_message_deflate=False,
        log_level=args.log_level,
        **tls,
    )
    logging.getLogger("uvicorn.error").addFilter(_client_fault_without_traceback)
    uvicorn.Server(config).run()
    return 0


def add_serve_parser(subparsers) -> None:
    serve = subparsers.add_parser(
        "serve", help="run the server (settings: SEAN_TOGETHER_* variables)"
    )
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument(
        "--data-dir", type=Path, default=None, help="database and recordings (default: ./data)"
    )
    serve.add_argument(
        "--time-scale",
        type=float,
        default=None,
        help="demos and tests only: run the clock K times faster",
    )
    serve.add_argument("--log-level", default="info")
    serve.add_argument(
        "--tls-cert",
        type=Path,
        default=None,
        metavar="FILE",
        help="serve HTTPS with this certificate (PEM, with its chain), so phones "
        'get a secure context (docs/console.md, "Phones on the lab network")',
    )
    serve.add_argument(
        "--tls-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="the certificate's private key (PEM)",
    )
    serve.add_argument(
        "--model",
        type=Path,
        default=None,
        help="a model file (sean-together train) that new sessions predict with",
    )
    serve.set_defaults(func=cmd_serve)


def _cmd_simulate(args: argparse.Namespace) -> int:
    import asyncio

    from clients.simulator.client import cli

    return asyncio.run(cli(args))


def _cmd_ros_adapter(args: argparse.Namespace) -> int:
    from clients.ros_adapter.cli import run

    return run(args)


def build_parser() -> argparse.ArgumentParser:
    from clients.ros_adapter.cli import add_arguments as add_ros_adapter_arguments
    from clients.simulator import demo
    from clients.simulator.client import add_arguments as add_simulate_arguments
    from protocol.cli import add_parsers as add_protocol_parsers
    from storage.cli import add_parsers as add_storage_parsers

    parser = argparse.ArgumentParser(
        prog="sean-together", description="Run SEAN TOGETHER studies and turn them into datasets."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    add_protocol_parsers(sub)
    add_serve_parser(sub)

    simulate = sub.add_parser(
        "simulate",
        help="stand in for SEAN and a participant (or a robot "
        "and a pedestrian's phone with --mode real)",
    )
    add_simulate_arguments(simulate)
    simulate.set_defaults(func=_cmd_simulate)
    ros_adapter = sub.add_parser(
        "ros-adapter",
        help="make a ROS 2 robot perform a session (the robot role; needs the [ros] extra)",
    )
    add_ros_adapter_arguments(ros_adapter)
    ros_adapter.set_defaults(func=_cmd_ros_adapter)
    demo_parser = sub.add_parser("demo", help="run a complete simulated session on a fresh server")
    demo.add_arguments(demo_parser)
    demo_parser.set_defaults(func=demo.cli)

    add_storage_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:  # e.g. piped into `head`
        return 0
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
