"""`sean-together baseline DATASET --protocol ...`: the paper's evaluations on an export."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from storage.evaluation.features import FEATURE_SETS
from storage.evaluation.protocols import MODELS, PROTOCOLS


def _models(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in MODELS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown model(s) {', '.join(unknown) or '(none)'}; choose from {', '.join(MODELS)}"
        )
    return names


def _sets(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in FEATURE_SETS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown feature set(s) {', '.join(unknown) or '(none)'}"
            f"; choose from {', '.join(FEATURE_SETS)}"
        )
    return names


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 1 <= value <= 1000:
        raise argparse.ArgumentTypeError("must be from 1 to 1000")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError("must be from 0 to 2**32 - 1")
    return value


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "baseline",
        help="the paper's evaluations on an export: Table 1 (annotation split), "
        "Fig. 6 (leave one participant out) or Table 3 (VR/real transfer), with R, RF, MLP, "
        "GNN and Transformer (needs the baseline extra; docs/dataset.md)",
    )
    p.add_argument("dataset", type=Path, help="an export folder")
    p.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="annotation-split",
        help="annotation-split (Table 1, default), lopo (Fig. 6) or transfer (Table 3)",
    )
    p.add_argument(
        "--models",
        type=_models,
        default=MODELS,
        metavar="LIST",
        help=f"comma-separated, from {','.join(MODELS)} (default: all)",
    )
    p.add_argument(
        "--feature-sets",
        type=_sets,
        default=None,
        metavar="LIST",
        help="comma-separated, from facial, nav, nav+facial (default: the paper's: "
        "all three for Table 1, nav+facial for Fig. 6, nav for Table 3)",
    )
    p.add_argument(
        "--questions",
        type=lambda t: [q.strip() for q in t.split(",") if q.strip()],
        default=None,
        metavar="LIST",
        help="comma-separated question ids (default: every question of the export)",
    )
    p.add_argument(
        "--seeds",
        type=_positive,
        default=None,
        metavar="N",
        help="train every model with seeds 0..N-1 (default: 10 for the annotation "
        "split, as the paper; 1 for lopo and transfer)",
    )
    p.add_argument(
        "--split-seed",
        type=_seed,
        default=0,
        help="seed of the test and train/validation splits (default 0)",
    )
    p.add_argument(
        "--group-by",
        choices=("participant", "code", "session"),
        default="participant",
        help="who is one participant: the participant id (default: one person across "
        "sessions, docs/dataset.md), the free-text participant code, or a session",
    )
    p.add_argument(
        "--mode",
        choices=("vr", "real", "all"),
        default=None,
        help="which samples by meta/mode (default: the paper's: VR for the annotation "
        "split and lopo when there are VR samples; transfer uses both)",
    )
    p.add_argument(
        "--resnet-weights",
        type=Path,
        default=None,
        metavar="FILE",
        help="torchvision's ImageNet ResNet-18 state_dict, to encode the occupancy "
        "crops (default: the export's map_resnet18, else the file at "
        "~/.cache/sean-together/resnet18-f37072fd.pth or torchvision's cache, else "
        "the 9x9 pooled crop)",
    )
    p.add_argument(
        "--pooled-occupancy",
        action="store_true",
        help="use the 9x9 mean-pooled crop even when ResNet-18 is available",
    )
    p.add_argument(
        "--max-epochs",
        type=_positive,
        default=None,
        metavar="N",
        help="the networks' epoch limit (default 100)",
    )
    p.add_argument(
        "--patience",
        type=_positive,
        default=None,
        metavar="N",
        help="stop a network after N epochs without a better validation loss (default 10)",
    )
    p.add_argument(
        "--threads",
        type=_positive,
        default=None,
        help="CPU threads for the forest and torch (default: torch's, forest 1)",
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="FILE",
        help="also write every number (per seed and fold) as JSON",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="FILE.png",
        help="draw Fig. 6: F1 per model and question, 5-class and binary, with error bars",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run_command)


def run_command(args: argparse.Namespace) -> int:
    from storage.dataset import DatasetError, load_dataset
    from storage.evaluation.features import EvaluationError
    from storage.evaluation.neural import PAPER_HYPERPARAMETERS
    from storage.evaluation.protocols import Config, run
    from storage.evaluation.report import as_json, format_results

    def progress(done: int, total: int, note: str) -> None:
        if not args.quiet:
            sys.stderr.write(f"\rbaseline: {done}/{total} {note[:60]:<60}")
            sys.stderr.flush()

    try:
        if args.plot is not None and args.protocol == "transfer":
            raise EvaluationError(
                "--plot draws Fig. 6 (--protocol lopo) or the annotation "
                "split's scores; the transfer protocol is a table"
            )
        ds = load_dataset(args.dataset, mmap=True)
        hyper = {
            m: replace(
                h, max_epochs=args.max_epochs or h.max_epochs, patience=args.patience or h.patience
            )
            for m, h in PAPER_HYPERPARAMETERS[args.protocol].items()
        }
        config = Config(
            protocol=args.protocol,
            hyperparameters=hyper,
            models=args.models,
            feature_sets=args.feature_sets,
            questions=args.questions,
            seeds=args.seeds,
            split_seed=args.split_seed,
            group_by=args.group_by,
            mode=args.mode,
            resnet_weights=args.resnet_weights,
            pooled_occupancy=args.pooled_occupancy,
            threads=args.threads,
        )
        results = run(ds, config, progress=progress)
        if not args.quiet:
            sys.stderr.write("\n")
        print(format_results(results))
        if args.json is not None:
            args.json.write_text(json.dumps(as_json(results), indent=1) + "\n", encoding="utf-8")
        if args.plot is not None:
            from storage.evaluation.plot import plot_fig6

            plot_fig6(results, args.plot)
    except (EvaluationError, DatasetError, OSError) as exc:
        if not args.quiet:
            sys.stderr.write("\n")
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
