"""The `sean-together` command."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from protocol.errors import StudyError
from protocol.study import load_study_text, parse_study


def _load_study(name_or_path: str):
    text, source = load_study_text(name_or_path)
    return parse_study(text, source=source)


def cmd_study_show(args: argparse.Namespace) -> int:
    text, _ = load_study_text(args.study)
    sys.stdout.write(text)
    return 0


def cmd_study_check(args: argparse.Namespace) -> int:
    study = _load_study(args.file)
    print(
        f"{args.file}: valid study {study.name!r}: {len(study.behaviours)} behaviours, "
        f"{len(study.questions)} questions, {len(study.tasks)} tasks"
    )
    return 0


def cmd_protocol_preview(args: argparse.Namespace) -> int:
    from protocol.preview import format_row, preview_rows

    study = _load_study(args.study)
    rows = preview_rows(
        study, seed=args.seed, task_duration_s=args.task_duration, answer_delay_s=args.answer_delay
    )
    for row in rows:
        print(json.dumps(row) if args.json else format_row(row))
    return 0


def cmd_protocol_schema(args: argparse.Namespace) -> int:
    from protocol.messages import json_schema

    print(json.dumps(json_schema(), indent=2, sort_keys=True))
    return 0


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
        ws_max_size=8 * 1024 * 1024,
        log_level=args.log_level,
        **tls,
    )
    logging.getLogger("uvicorn.error").addFilter(_client_fault_without_traceback)
    uvicorn.Server(config).run()
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from storage.dataset import DatasetError, load_dataset
    from storage.model import ModelError, train

    try:
        ds = load_dataset(args.dataset)
        model = train(ds, feature_set=args.feature_set, seed=args.seed)
    except (DatasetError, ModelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:
        print(
            f"error: training needs scikit-learn and skops: pip install "
            f"'sean-together[baseline]' ({exc})",
            file=sys.stderr,
        )
        return 2
    path = model.save(args.out)
    t = model.trained_on
    print(
        f"trained {model.feature_set} forests for {', '.join(model.question_ids)} on "
        f"{t['samples']} samples of {t['sessions']} sessions; wrote {path}"
    )
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from storage.doctor import diagnose, format_report
    from storage.recovery import is_complete, recover

    report = diagnose(args.recording)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    if args.recover:
        if is_complete(args.recording) and report["damage"] is None:
            print("nothing to recover: the recording is complete")
        else:
            done = recover(args.recording)
            print(
                f"recovered {done.messages} messages on {done.channels} channels into "
                f"{done.path}; the damaged original is {done.damaged}"
            )
    return 0 if report["complete"] or args.recover else 1


def cmd_simulate(args: argparse.Namespace) -> int:
    import asyncio

    from clients.simulator.client import cli

    return asyncio.run(cli(args))


def cmd_demo(args: argparse.Namespace) -> int:
    from server.demo import run_demo

    return run_demo(
        data_dir=args.data_dir,
        time_scale=args.time_scale,
        mode=args.mode,
        seed=args.seed,
        keep_serving=args.keep_serving,
        port=args.port,
        predict=args.predict,
    )


def cmd_ros_adapter(args: argparse.Namespace) -> int:
    from clients.ros_adapter.cli import run

    return run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sean-together", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    study = sub.add_parser("study", help="show or check study definitions").add_subparsers(
        dest="study_command", required=True
    )
    show = study.add_parser("show", help="print a study as TOML ('default': the paper's protocol)")
    show.add_argument("study", nargs="?", default="default")
    show.set_defaults(func=cmd_study_show)
    check = study.add_parser("check", help="validate a study file")
    check.add_argument("file")
    check.set_defaults(func=cmd_study_check)

    proto = sub.add_parser("protocol", help="the protocol engine and wire protocol").add_subparsers(
        dest="protocol_command", required=True
    )
    preview = proto.add_parser("preview", help="print the schedule of one task")
    preview.add_argument("--study", default="default", help="a study file, or 'default'")
    preview.add_argument("--seed", type=int, default=0)
    preview.add_argument(
        "--task-duration",
        type=float,
        default=None,
        metavar="SECONDS",
        help="active seconds until the goal is reached (default: the time limit)",
    )
    preview.add_argument(
        "--answer-delay",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="wall seconds each simulated answer takes",
    )
    preview.add_argument("--json", action="store_true", help="one JSON object per line")
    preview.set_defaults(func=cmd_protocol_preview)
    schema = proto.add_parser("schema", help="print the wire protocol's JSON Schema")
    schema.set_defaults(func=cmd_protocol_schema)

    serve = sub.add_parser("serve", help="run the server (settings: SEAN_TOGETHER_* variables)")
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

    doctor = sub.add_parser("doctor", help="report a recording's health; --recover repairs it")
    doctor.add_argument("recording", type=Path)
    doctor.add_argument(
        "--recover",
        action="store_true",
        help="rewrite a damaged recording as a complete file (keeps the original "
        "as RECORDING.damaged)",
    )
    doctor.add_argument("--json", action="store_true")
    doctor.set_defaults(func=cmd_doctor)

    from clients.simulator.client import add_arguments

    simulate = sub.add_parser(
        "simulate",
        help="stand in for SEAN and a participant (or a robot "
        "and a pedestrian's phone with --mode real)",
    )
    add_arguments(simulate)
    simulate.set_defaults(func=cmd_simulate)

    from clients.ros_adapter.cli import add_arguments as add_ros_arguments

    ros_adapter = sub.add_parser(
        "ros-adapter",
        help="make a ROS 2 robot perform a session (the robot role; needs the [ros] extra)",
    )
    add_ros_arguments(ros_adapter)
    ros_adapter.set_defaults(func=cmd_ros_adapter)
    fit = sub.add_parser(
        "train",
        help="train the live model: the paper's random forest per "
        "question on an export (docs/prediction.md)",
    )
    fit.add_argument("dataset", type=Path, help="an export folder (sean-together export)")
    fit.add_argument("--out", type=Path, required=True, help="the model file to write")
    fit.add_argument("--feature-set", choices=("nav", "facial", "nav+facial"), default="nav+facial")
    fit.add_argument("--seed", type=int, default=0)
    fit.set_defaults(func=cmd_train)

    demo = sub.add_parser("demo", help="run a complete simulated session on a fresh server")
    demo.add_argument("--data-dir", type=Path, default=Path("data/demo"))
    demo.add_argument(
        "--time-scale",
        type=float,
        default=20.0,
        help="clock speed of the demo server and simulator (default 20)",
    )
    demo.add_argument("--mode", choices=("vr", "real"), default="vr")
    demo.add_argument(
        "--seed",
        type=int,
        default=None,
        help="default: the number of this run in the data folder (1, 2, ...)",
    )
    demo.add_argument("--port", type=int, default=None, help="default: a free port")
    demo.add_argument(
        "--keep-serving",
        action="store_true",
        help="keep the server up after the session, to look at it in the console",
    )
    demo.add_argument(
        "--predict",
        action="store_true",
        help="train the live model on the folder's earlier sessions (at least "
        "three) and predict this one live (docs/prediction.md)",
    )
    demo.set_defaults(func=cmd_demo)

    from storage.export_cli import add_parsers as add_dataset_parsers

    add_dataset_parsers(sub)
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
