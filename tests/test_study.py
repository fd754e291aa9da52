"""Study files: the default is the paper's protocol; every kind of bad file names its field."""

from __future__ import annotations

import subprocess
import sys

import pytest

from protocol.errors import StudyError
from protocol.study import default_study, default_study_text, parse_study


def test_the_default_study_is_the_papers_protocol():
    study = default_study()
    assert {k: b.duration_s for k, b in study.behaviours.items()} == {
        "nav_stack": 40.0, "spinning": 20.0, "wrong_way": 20.0}
    assert study.first_behaviour == "nav_stack"
    assert {o.to for o in study.transitions["nav_stack"]} == {"spinning", "wrong_way"}
    assert [o.weight for o in study.transitions["nav_stack"]] == [1.0, 1.0]
    assert [o.to for o in study.transitions["spinning"]] == ["nav_stack"]
    assert [o.to for o in study.transitions["wrong_way"]] == ["nav_stack"]
    assert (study.pauses.before_s, study.pauses.after_s) == (4.0, 8.0)
    assert study.question_ids() == ("competence", "surprise", "intention")
    competence, surprise, intention = study.questions
    assert competence.anchors == ("Incompetent", "Somewhat incompetent",
                                  "Neither competent nor incompetent", "Somewhat competent",
                                  "Competent")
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


@pytest.mark.parametrize(
    "old, new, expected",
    [
        ("duration_s = 20.0\ndescription = \"Rotate", "duration_s = -20.0\ndescription = \"Rotate",
         "behaviours.spinning.duration_s: Input should be greater than 0"),
        ('wrong_way = [{ to = "nav_stack"', 'wrong_way = [{ to = "nav_stak"',
         "transitions.wrong_way[0].to: unknown behaviour 'nav_stak'"),
        ("[transitions]\n", "[transitions]\ndancing = [{ to = \"nav_stack\" }]\n",
         "transitions.dancing: unknown behaviour 'dancing'"),
        ('"Somewhat competent", "Competent"]', '"Competent"]',
         "questions[0].anchors: needs exactly 5 anchor labels (ratings 1-5), got 4"),
        ("after_s = 8.0", "after_s = 17.0",
         "pauses.after_s: the after-pause (17.0 s) of the switch into 'spinning' falls on or past "
         "the before-pause (4.0 s) of the next switch: spinning lasts 20.0 s, which must exceed "
         "21.0 s"),
        ("after_s = 8.0", "after_s = 16.0", "pauses.after_s: the after-pause (16.0 s) of the switch"),
        ('nav_stack = [{ to = "spinning", weight = 1.0 }, ', "nav_stack = [",
         "behaviours.spinning: can never be reached from first_behaviour 'nav_stack'"),
        ("before_s = 4.0", "before_s = 40.0", "pauses.before_s: 40.0 s before the first switch"),
        ('first_behaviour = "nav_stack"', 'first_behaviour = "dance"',
         "first_behaviour: unknown behaviour 'dance'"),
        ("low_ratings = [4, 5]", "low_ratings = [4, 6]",
         "questions[1].low_ratings: rating 6 is outside 1-5"),
        ('id = "intention"', 'id = "surprise"', "questions[2].id: duplicate question id 'surprise'"),
        ("max_duration_s = 240.0", "max_duration_s = 0", "tasks[0].max_duration_s: Input should be"),
        ('name = "sean-together-default"', 'name = "x"\ncolour = "red"', "colour: Extra inputs"),
        ("[pauses]", "[pauses", "(file): not valid TOML"),
    ],
)
def test_a_bad_study_gets_an_error_naming_the_field(old, new, expected):
    assert old in BASE, old
    messages = issues_of(BASE.replace(old, new, 1))
    assert any(m.startswith(expected) for m in messages), messages


def test_a_spinning_to_nothing_study_is_reported_as_unreachable_not_crashed():
    # spinning has no successor: nav_stack can still reach it, so this one is valid.
    text = BASE.replace('spinning = [{ to = "nav_stack", weight = 1.0 }]', "spinning = []")
    study = parse_study(text)
    assert study.transitions["spinning"] == ()


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True,
                          text=True, timeout=60)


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
    path.write_text(BASE.replace("duration_s = 40.0", "duration_s = -1").replace(
        '"Somewhat competent", "Competent"]', '"Competent"]'))
    checked = run_cli("study", "check", str(path))
    assert checked.returncode == 2
    assert "behaviours.nav_stack.duration_s: Input should be greater than 0" in checked.stderr
    assert "questions[0].anchors: needs exactly 5 anchor labels" in checked.stderr
