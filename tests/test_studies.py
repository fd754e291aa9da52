"""The study factory of the tests: overrides that name no field fail, and the text round-trips."""

from __future__ import annotations

import tomllib

import pytest

from protocol.study import StudyError, default_study, default_study_text
from tests.studies import DELETE, UnknownStudyKey, make_study, study_data, study_toml


def test_no_overrides_give_the_default_study_back():
    assert tomllib.loads(study_toml()) == tomllib.loads(default_study_text())
    assert make_study() == default_study()


def test_dotted_wildcard_and_nested_overrides_reach_their_fields():
    study = make_study(
        {"tasks.*.max_duration_s": 30.0, "tasks.1.name": "second"},
        pauses={"before_s": 0.5},
        advance="manual",
    )
    assert [t.max_duration_s for t in study.tasks] == [30.0] * 4
    assert study.tasks[1].name == "second" and study.advance == "manual"
    assert study.pauses.before_s == 0.5 and study.pauses.after_s == 8.0


@pytest.mark.parametrize(
    "overrides, nested",
    [
        ({"pause.before_s": 1.0}, {}),
        ({"tasks.4.name": "fifth"}, {}),
        ({"behaviours.nav_stack.duraton_s": 1.0}, {}),
        ({}, {"pauses": {"befor_s": 1.0}}),
        ({}, {"nme": "x"}),
    ],
)
def test_an_override_that_names_no_field_raises(overrides, nested):
    with pytest.raises(UnknownStudyKey):
        study_data(overrides, **nested)


def test_a_broken_variant_is_refused_unless_asked_for():
    with pytest.raises(StudyError):
        study_toml({"pauses.before_s": -1.0})
    text = study_toml({"tasks.0.max_duration_s": DELETE}, check=False)
    assert "max_duration_s" not in tomllib.loads(text)["tasks"][0]
