"""The `sean-together` command."""

from __future__ import annotations

import argparse
import json
import sys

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
    print(f"{args.file}: valid study {study.name!r}: {len(study.behaviours)} behaviours, "
          f"{len(study.questions)} questions, {len(study.tasks)} tasks")
    return 0


def cmd_protocol_preview(args: argparse.Namespace) -> int:
    from protocol.preview import format_row, preview_rows

    study = _load_study(args.study)
    rows = preview_rows(study, seed=args.seed, task_duration_s=args.task_duration,
                        answer_delay_s=args.answer_delay)
    for row in rows:
        print(json.dumps(row) if args.json else format_row(row))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sean-together", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    study = sub.add_parser("study", help="show or check study definitions").add_subparsers(
        dest="study_command", required=True)
    show = study.add_parser("show", help="print a study as TOML ('default': the paper's protocol)")
    show.add_argument("study", nargs="?", default="default")
    show.set_defaults(func=cmd_study_show)
    check = study.add_parser("check", help="validate a study file")
    check.add_argument("file")
    check.set_defaults(func=cmd_study_check)

    proto = sub.add_parser("protocol", help="the protocol engine and wire protocol").add_subparsers(
        dest="protocol_command", required=True)
    preview = proto.add_parser("preview", help="print the schedule of one task")
    preview.add_argument("--study", default="default", help="a study file, or 'default'")
    preview.add_argument("--seed", type=int, default=0)
    preview.add_argument("--task-duration", type=float, default=None, metavar="SECONDS",
                         help="active seconds until the goal is reached (default: the time limit)")
    preview.add_argument("--answer-delay", type=float, default=0.0, metavar="SECONDS",
                         help="wall seconds each simulated answer takes")
    preview.add_argument("--json", action="store_true", help="one JSON object per line")
    preview.set_defaults(func=cmd_protocol_preview)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
