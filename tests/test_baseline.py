"""`sean-together baseline` on an export of simulated sessions: the random forest beats the random
baseline, leave-one-participant-out, and the table is laid out like the paper's Table 1."""

from __future__ import annotations

import argparse
import re

import numpy as np
import pytest

import sklearn  # noqa: F401 - in the test extra: a missing install must fail, not skip

from storage.baseline import FEATURE_SETS, evaluate, feature_matrix, format_table
from storage.dataset import load_dataset  # noqa: E402
from storage.export import ExportOptions, export_dataset  # noqa: E402
from storage.export_cli import add_parsers  # noqa: E402
from tests.test_export import SIM_PARTICIPANTS, simulated_study  # noqa: E402


@pytest.fixture
def exported(tmp_path_factory):
    data = simulated_study(tmp_path_factory)
    out = tmp_path_factory.mktemp("baseline-export")
    export_dataset(data, out, ExportOptions(), progress=False, warn=lambda m: None, force=True)
    return load_dataset(out, mmap=True)


def test_the_forest_beats_the_random_baseline_on_binary_competence(exported):
    ds = exported
    assert len(set(ds.meta["participant_code"].tolist())) == len(SIM_PARTICIPANTS) >= 3
    results = evaluate(ds, questions=["competence"])
    assert results.folds == len(SIM_PARTICIPANTS)
    # The simulated participants rate what the robot did, and react to it in their faces.
    for feature_set in ("nav+facial", "facial"):
        forest = results.get("competence", "RF", feature_set, "binary_f1")
        random = results.get("competence", "R", feature_set, "binary_f1")
        assert len(forest.values) == results.folds
        assert forest.mean > random.mean, (feature_set, forest.values, random.values)
    # Seeds are fixed: the same export gives the same scores.
    again = evaluate(ds, questions=["competence"], feature_sets=["facial"])
    assert again.get("competence", "RF", "facial", "f1").values == \
        results.get("competence", "RF", "facial", "f1").values
    assert again.get("competence", "R", "facial", "mae").values == \
        results.get("competence", "R", "facial", "mae").values


def test_the_feature_sets_are_built_from_the_documented_groups(exported):
    ds = exported
    n, t = len(ds), 40
    facial = feature_matrix(ds, "facial")
    nav = feature_matrix(ds, "nav")
    both = feature_matrix(ds, "nav+facial")
    assert facial.shape == (n, t * 73 + t * 2)  # values, then eye and lip validity per step
    assert both.shape[1] == nav.shape[1] + facial.shape[1]
    assert np.isfinite(both).all()  # masked NaNs become 0, with the mask beside them
    assert set(FEATURE_SETS) == {"facial", "nav", "nav+facial"}


def test_the_baseline_command_prints_a_table_like_the_papers(exported, capsys, tmp_path):
    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["baseline", str(exported.path), "--feature-sets", "facial",
                              "--quiet", "--json", str(tmp_path / "scores.json")])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "F1-Score" in out and "Accuracy" in out and "Mean Absolute Error" in out
    assert "Facial" in out and "Binary" in out
    for question in ("competence", "surprise", "intention"):
        assert question in out
    rows = [line for line in out.splitlines() if re.match(r"^\w*\s+(R|RF)\s+\d\.\d\d ± ", line)]
    assert len(rows) == 12  # R and RF per question, 5-class and binary
    assert (tmp_path / "scores.json").exists()
    table = format_table(evaluate(exported, questions=["competence"], feature_sets=["facial"]))
    cells = re.findall(r"\d\.\d\d ± \d\.\d\d", table)
    assert len(cells) == 2 * 5  # R and RF x (F1, accuracy, MAE, binary F1, binary accuracy)
