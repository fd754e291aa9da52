"""`sean-together baseline` on a real export of simulated sessions (a live server, the simulator
over websockets, `export_dataset`): the forest beats the random baseline leave-one-participant-
out, the Nav. features carry the participant's gaze, and the tables come out in the paper's
layouts. The models and protocols in depth: tests/test_evaluation.py (synthetic exports)."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest
import sklearn  # noqa: F401 - in the test extra: a missing install must fail, not skip

from server.cli import main
from storage.baseline import FEATURE_SETS, Config, build_inputs, run
from storage.dataset import load_dataset
from storage.export import ExportOptions, export_dataset
from tests.test_export import SIM_PARTICIPANTS, simulated_study


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    data = simulated_study(tmp_path_factory)
    out = tmp_path_factory.mktemp("baseline-export")
    export_dataset(data, out, ExportOptions(), progress=False, warn=lambda m: None, force=True)
    return load_dataset(out, mmap=True)


def test_the_forest_beats_the_random_baseline_leave_one_participant_out(exported):
    ds = exported
    assert len(set(ds.meta["participant_code"].tolist())) == len(SIM_PARTICIPANTS) >= 3
    # Fig. 6's protocol (Nav.+Facial features), over five seeds: one participant's eight test
    # samples make one seed's F1 a coarse figure, for the random draws as much as the forest.
    config = Config(protocol="lopo", models=("random", "rf"), questions=["competence"], seeds=5)
    results = run(ds, config)
    assert len(results.splits[""]) == len(SIM_PARTICIPANTS)
    # The simulated participants rate what the robot did, and react to it in their faces.
    forest = results.cell("competence", "rf", "nav+facial", "binary_f1")
    random = results.cell("competence", "random", "nav+facial", "binary_f1")
    assert len(forest.values) == len(SIM_PARTICIPANTS)
    assert forest.mean > random.mean, (forest.values, random.values)
    # Seeds are fixed: the same export gives the same scores (the first seed's, run again).
    again = run(ds, replace(config, seeds=1))
    first = [r.scores for r in results.runs if r.seed == again.runs[0].seed]
    assert [r.scores for r in again.runs] == first


def test_the_nav_features_are_what_the_navigation_rendering_showed(exported):
    ds = exported
    assert FEATURE_SETS["nav"] == ("spatial", "goal", "occupancy", "gaze")
    nav, facial = build_inputs(ds, "nav"), build_inputs(ds, "facial")
    gaze = [i for i, c in enumerate(nav.columns) if c.startswith("gaze_direction[")]
    assert len(gaze) == 3
    valid = np.asarray(ds.features["gaze_direction_mask"])
    assert valid.any()  # the simulator sends gaze, so the column holds data
    assert np.allclose(
        nav.steps[..., gaze][valid], np.asarray(ds.features["gaze_direction"])[valid]
    )
    assert facial.steps.shape == (len(ds), 40, 73 + 2)  # values, then eye and lip validity
    assert np.isfinite(nav.flat()).all()  # masked NaNs become 0 for the forest


def test_the_command_prints_table1_from_a_real_export(exported, capsys, tmp_path):
    out = tmp_path / "scores.json"
    assert (
        main(
            [
                "baseline",
                str(exported.path),
                "--models",
                "random,rf",
                "--seeds",
                "1",
                "--feature-sets",
                "facial,nav",
                "--quiet",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "Table 1 protocol" in printed and "one before and one after" in printed
    assert "F1-Score" in printed and "Accuracy" in printed and "Mean Absolute Error" in printed
    for question in ("Competence", "Surprise", "Intention"):
        assert question in printed
    rows = [line for line in printed.splitlines() if re.match(r"^\w*\s+(R|RF)\s+\d\.\d\d ", line)]
    assert len(rows) == 12  # R and RF per question, 5-class and binary
    assert not any("±" in row for row in rows)  # one seed: no spread to show
    report = json.loads(out.read_text())
    assert report["dataset"]["manifest_sha256"] and report["seeds"] == [0]
    assert report["feature_sets"]["nav"]["occupancy"]["kind"] == "pooled-9x9"
    assert report["feature_sets"]["facial"]["occupancy"] is None
    test = report["splits"][""][0]["test_samples"]
    assert len(test) == 2 * len(SIM_PARTICIPANTS)
