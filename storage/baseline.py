"""Compatibility: `sean-together baseline` moved to the `storage.evaluation` package (the paper's
three protocols and five methods). This module keeps the old import names working."""

from storage.evaluation import (
    FEATURE_SETS,
    Config,
    EvaluationError,
    Results,
    as_json,
    build_inputs,
    format_results,
    run,
)
from storage.evaluation.cli import run_command
from storage.evaluation.features import TABLE_NAMES, pooled_occupancy
from storage.evaluation.splits import participant_groups

BaselineError = EvaluationError

__all__ = [
    "FEATURE_SETS",
    "TABLE_NAMES",
    "BaselineError",
    "Config",
    "Results",
    "as_json",
    "build_inputs",
    "format_results",
    "participant_groups",
    "pooled_occupancy",
    "run",
    "run_command",
]
