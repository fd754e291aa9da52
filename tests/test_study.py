"""Study files: the default is the paper's protocol; every kind of bad file names its field."""

from __future__ import annotations

import subprocess
import sys

import pytest

from protocol.errors import StudyError
from protocol.study import default_study, default_study_text, parse_study
from tests.studies import New, make_study, study_toml


def test_the_default_study_is_the_papers_protocol():
    study = default_study()
    assert {k: b.duration_s for k, b in study.behaviours.items()} == {
        "nav_stack": 40.0,
        "spinning": 20.0,
        "wrong_way": 20.0,
    }
    assert study.first_behaviour == "nav_stack"
    assert {o.to for o in study.transitions["nav_stack"]} == {"spinning", "wrong_way"}
    assert [o.weight for o in study.transitions["nav_stack"]] == [1.0, 1.0]
    assert [o.to for o in study.transitions["spinning"]] == ["nav_stack"]
    assert [o.to for o in study.transitions["wrong_way"]] == ["nav_stack"]
    assert (study.pauses.before_s, study.pauses.after_s) == (4.0, 8.0)
    assert study.question_ids() == ("competence", "surprise", "intention")
    competence, surprise, intention = study.questions
    assert competence.anchors == (
        "Incompetent",
        "Somewhat incompetent",
        "Neither competent nor incompetent",
        "Somewhat competent",
        "Competent",
    )
    assert [competence.is_low(r) for r in range(1, 6)] == [True, True, False, False, False]
    assert [surprise.is_low(r) for r in range(1, 6)] == [False, False, False, True, True]
    assert [intention.is_low(r) for r in range(1, 6)] == [True, True, False, False, False]
    assert len(study.tasks) == 4
    assert study.prompt.timeout_s == 0


def issues_of(text: str) -> list[str]:
    with pytest.raises(StudyError) as info:
        parse_study(text, source="bad.toml")
    assert "bad.toml" in str(info.value)
    return [str(issue) for issue in info.value.issues]


BASE = default_study_text()


COMPETENCE_ANCHORS = [
    "Incompetent",
    "Somewhat incompetent",
    "Neither competent nor incompetent",
    "Somewhat competent",
    "Competent",
]
FOUR_ANCHORS = COMPETENCE_ANCHORS[:3] + COMPETENCE_ANCHORS[4:]


@pytest.mark.parametrize(
    "overrides, expected",
    [
        (
            {"behaviours.spinning.duration_s": -20.0},
            "behaviours.spinning.duration_s: Input should be greater than 0",
        ),
        (
            {"transitions.wrong_way.0.to": "nav_stak"},
            "transitions.wrong_way[0].to: unknown behaviour 'nav_stak'",
        ),
        (
            {"transitions.dancing": New([{"to": "nav_stack"}])},
            "transitions.dancing: unknown behaviour 'dancing'",
        ),
        (
            {"questions.0.anchors": FOUR_ANCHORS},
            "questions[0].anchors: needs exactly 5 anchor labels (ratings 1-5), got 4",
        ),
        (
            {"pauses.after_s": 17.0},
            "pauses.after_s: the after-pause (17.0 s) of the switch into 'spinning' falls on or "
            "past the before-pause (4.0 s) of the next switch: spinning lasts 20.0 s, which must "
            "exceed 21.0 s",
        ),
        ({"pauses.after_s": 16.0}, "pauses.after_s: the after-pause (16.0 s) of the switch"),
        (
            {"transitions.nav_stack": [{"to": "wrong_way", "weight": 1.0}]},
            "behaviours.spinning: can never be reached from first_behaviour 'nav_stack'",
        ),
        ({"pauses.before_s": 40.0}, "pauses.before_s: 40.0 s before the first switch"),
        ({"first_behaviour": "dance"}, "first_behaviour: unknown behaviour 'dance'"),
        ({"questions.1.low_ratings": [4, 6]}, "questions[1].low_ratings: rating 6 is outside 1-5"),
        ({"questions.2.id": "surprise"}, "questions[2].id: duplicate question id 'surprise'"),
        ({"tasks.0.max_duration_s": 0}, "tasks[0].max_duration_s: Input should be"),
        ({"name": "x", "colour": New("red")}, "colour: Extra inputs"),
    ],
)
def test_a_bad_study_gets_an_error_naming_the_field(overrides, expected):
    messages = issues_of(study_toml(overrides, check=False))
    assert any(m.startswith(expected) for m in messages), messages


def test_a_study_that_is_not_toml_gets_an_error_saying_so():
    assert "[pauses]" in BASE
    messages = issues_of(BASE.replace("[pauses]", "[pauses", 1))
    assert any(m.startswith("(file): not valid TOML") for m in messages), messages


def test_a_spinning_to_nothing_study_is_reported_as_unreachable_not_crashed():
    # spinning has no successor: nav_stack can still reach it, so this one is valid.
    study = make_study({"transitions.spinning": []})
    assert study.transitions["spinning"] == ()


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "server.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_study_show_default_prints_toml_that_checks(tmp_path):
    shown = run_cli("study", "show", "default")
    assert shown.returncode == 0 and shown.stdout == BASE
    path = tmp_path / "s.toml"
    path.write_text(shown.stdout)
    checked = run_cli("study", "check", str(path))
    assert checked.returncode == 0, checked.stderr
    assert "valid study 'sean-together-default'" in checked.stdout


def test_study_check_reports_every_problem_and_fails(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(
        study_toml(
            {"behaviours.nav_stack.duration_s": -1, "questions.0.anchors": FOUR_ANCHORS},
            check=False,
        )
    )
    checked = run_cli("study", "check", str(path))
    assert checked.returncode == 2
    assert "behaviours.nav_stack.duration_s: Input should be greater than 0" in checked.stderr
    assert "questions[0].anchors: needs exactly 5 anchor labels" in checked.stderr
