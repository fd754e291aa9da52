"""The storage subcommands of `sean-together` (assembled by server/cli.py): `export`, `train`,
`doctor`, and `baseline` (defined in storage/evaluation/cli.py)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# The server's setting for its database (server/settings.py: SEAN_TOGETHER_ + database_url).
DATABASE_URL_VARIABLE = "SEAN_TOGETHER_DATABASE_URL"


def database_url(args: argparse.Namespace) -> str | None:
    """--database-url, else the server's own setting: the command line is the layer that reads
    the server's environment; storage/ is given the URL."""
    return args.database_url or os.environ.get(DATABASE_URL_VARIABLE) or None


def cmd_export(args: argparse.Namespace) -> int:
    from storage.export import ExportError, ExportOptions, export_dataset
    from storage.occupancy import ResNetUnavailable

    try:
        options = ExportOptions(
            window_s=args.window_s,
            rate_hz=args.rate_hz,
            tolerance_s=args.tolerance_s,
            radius_m=args.radius_m,
            max_people=args.max_people,
            fov_deg=args.fov_deg,
            rear_fov_deg=args.rear_fov_deg,
            occupancy_px=args.occupancy_px,
            all_prompts=args.all_prompts,
            resnet_weights=args.resnet_weights,
        )
        report = export_dataset(
            args.data_dir,
            args.out,
            options,
            sessions=args.session or None,
            progress=not args.quiet,
            force=args.force,
            database_url=database_url(args),
        )
    except (ExportError, ResNetUnavailable, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    skipped = report.skipped_sessions
    print(
        f"exported {report.samples} sample{'s' if report.samples != 1 else ''} from "
        f"{report.sessions} "
        f"session{'s' if report.sessions != 1 else ''} to {report.out}"
        + (f"; {len(skipped)} sessions skipped" if skipped else "")
        + (f"; {len(report.warnings)} warnings (in the manifest)" if report.warnings else "")
    )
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


def add_parsers(subparsers) -> None:
    doctor = subparsers.add_parser(
        "doctor", help="report a recording's health; --recover repairs it"
    )
    doctor.add_argument("recording", type=Path)
    doctor.add_argument(
        "--recover",
        action="store_true",
        help="rewrite a damaged recording as a complete file (keeps the original "
        "as RECORDING.damaged)",
    )
    doctor.add_argument("--json", action="store_true")
    doctor.set_defaults(func=cmd_doctor)

    fit = subparsers.add_parser(
        "train",
        help="train the live model: the paper's random forest per "
        "question on an export (docs/prediction.md)",
    )
    fit.add_argument("dataset", type=Path, help="an export folder (sean-together export)")
    fit.add_argument("--out", type=Path, required=True, help="the model file to write")
    fit.add_argument("--feature-set", choices=("nav", "facial", "nav+facial"), default="nav+facial")
    fit.add_argument("--seed", type=int, default=0)
    fit.set_defaults(func=cmd_train)

    export = subparsers.add_parser(
        "export",
        help="turn sessions into the SEAN TOGETHER dataset (one sample per answered "
        "prompt; docs/dataset.md)",
    )
    export.add_argument(
        "--data-dir",
        type=Path,
        required=True,
        help="the server's data folder (sean-together.db and recordings/)",
    )
    export.add_argument(
        "--database-url",
        default=None,
        metavar="URL",
        help="the database the server wrote, as `serve` takes it (default: "
        f"${DATABASE_URL_VARIABLE} if set, else DATA_DIR/sean-together.db); e.g. "
        "postgresql+psycopg://user@host/db",
    )
    export.add_argument("--out", type=Path, required=True, help="the dataset folder to write")
    export.add_argument(
        "--session",
        action="append",
        metavar="ID",
        help="export only this session (repeat for several); default: all",
    )
    export.add_argument(
        "--window-s",
        type=float,
        default=8.0,
        help="seconds of unpaused time before each prompt (default 8)",
    )
    export.add_argument("--rate-hz", type=float, default=5.0, help="steps per second (default 5)")
    export.add_argument(
        "--tolerance-s",
        type=float,
        default=0.2,
        help="a step without a sample this close is masked (default 0.2)",
    )
    export.add_argument(
        "--radius-m",
        type=float,
        default=7.2,
        help="other pedestrians within this distance of the robot (default 7.2)",
    )
    export.add_argument(
        "--max-people",
        type=int,
        default=10,
        help="pedestrian slots per step, nearest first (default 10; the paper's "
        "real-world comparison: 5)",
    )
    export.add_argument(
        "--fov-deg",
        type=float,
        default=None,
        help="keep only pedestrians within this field of view forward and the "
        "same backward (the paper's real-world comparison: 120); default: all "
        "around",
    )
    export.add_argument(
        "--rear-fov-deg",
        type=float,
        default=None,
        help="backward field of view, if not the same as --fov-deg (0: none)",
    )
    export.add_argument(
        "--occupancy-px",
        type=int,
        default=72,
        help="pixels per side of the 7.2 m occupancy crop (default 72: 0.1 m)",
    )
    export.add_argument(
        "--resnet-weights",
        type=Path,
        default=None,
        metavar="FILE",
        help="a torchvision-layout ResNet-18 state_dict: adds the 512-d "
        "map_resnet18 embedding (needs the resnet extra)",
    )
    export.add_argument(
        "--all-prompts",
        action="store_true",
        help="also prompts that were skipped, timed out or missed (no labels)",
    )
    export.add_argument("--force", action="store_true", help="replace an existing export in OUT")
    export.add_argument("--quiet", action="store_true", help="no progress bar")
    export.set_defaults(func=cmd_export)

    from storage.evaluation.cli import add_parser as add_baseline_parser

    add_baseline_parser(subparsers)
