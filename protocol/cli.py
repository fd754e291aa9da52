"""The `study` and `protocol` subcommands of `sean-together` (assembled by server/cli.py): show
and check study files, preview a task's schedule, print the wire protocol's JSON Schema."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from protocol.study import Study, load_study_text, parse_study

if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]


def _load_study(name_or_path: str) -> Study:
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


def add_parsers(subparsers: Subparsers) -> None:
    study = subparsers.add_parser("study", help="show or check study definitions")
    study_commands = study.add_subparsers(dest="study_command", required=True)
    show = study_commands.add_parser(
        "show", help="print a study as TOML ('default': the paper's protocol)"
    )
    show.add_argument("study", nargs="?", default="default")
    show.set_defaults(func=cmd_study_show)
    check = study_commands.add_parser("check", help="validate a study file")
    check.add_argument("file")
    check.set_defaults(func=cmd_study_check)

    proto = subparsers.add_parser("protocol", help="the protocol engine and wire protocol")
    proto_commands = proto.add_subparsers(dest="protocol_command", required=True)
    preview = proto_commands.add_parser("preview", help="print the schedule of one task")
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
    schema = proto_commands.add_parser("schema", help="print the wire protocol's JSON Schema")
    schema.set_defaults(func=cmd_protocol_schema)
