"""Study definitions: the TOML file a researcher writes, validated into a `Study`.

Field validation is pydantic's; the checks that relate fields to each other (the transition table,
reachability, pause offsets against durations) run after it, and every problem names its field.
"""

from __future__ import annotations

import tomllib
from collections import deque
from importlib import resources
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from protocol.errors import StudyError, StudyIssue

NS_PER_S = 1_000_000_000
# The answer scale: a rating is an integer RATING_MIN to RATING_MAX (a 5-point Likert item).
RATING_MIN, RATING_MAX = 1, 5
RATINGS = tuple(range(RATING_MIN, RATING_MAX + 1))


def seconds_to_ns(seconds: float) -> int:
    return round(seconds * NS_PER_S)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Behaviour(_Strict):
    duration_s: float = Field(gt=0, description="How long the behaviour lasts, in active seconds.")
    description: str = ""


class Transition(_Strict):
    to: str
    weight: float = Field(default=1.0, gt=0)


class Pauses(_Strict):
    before_s: float = Field(default=4.0, gt=0, description="Pause this long before every switch.")
    after_s: float = Field(default=8.0, gt=0, description="Pause this long after every switch.")


class PromptPolicy(_Strict):
    timeout_s: float = Field(
        default=0.0, ge=0, description="Wall seconds before an unanswered prompt closes; 0 waits."
    )


class Question(_Strict):
    id: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    text: str = Field(min_length=1)
    anchors: tuple[str, ...] = Field(description="Labels of ratings 1 to 5, in order.")
    low_ratings: tuple[int, ...] = Field(
        min_length=1, description="Ratings whose binary label is 'low' (poor performance)."
    )

    @field_validator("anchors")
    @classmethod
    def _five_anchors(cls, anchors: tuple[str, ...]) -> tuple[str, ...]:
        if len(anchors) != len(RATINGS):
            raise ValueError(
                f"needs exactly {len(RATINGS)} anchor labels (ratings {RATING_MIN}-{RATING_MAX}), "
                f"got {len(anchors)}"
            )
        return anchors

    def is_low(self, rating: int) -> bool:
        return rating in self.low_ratings


class Pose2D(_Strict):
    x: float
    y: float
    yaw: float = 0.0


class Task(_Strict):
    name: str = Field(min_length=1)
    start: Pose2D
    goal: Pose2D
    max_duration_s: float = Field(gt=0, description="Active seconds after which the task ends.")


class Study(_Strict):
    name: str = Field(min_length=1)
    description: str = ""
    first_behaviour: str = "nav_stack"
    advance: Literal["auto", "manual"] = "auto"
    behaviours: dict[str, Behaviour] = Field(min_length=1)
    transitions: dict[str, tuple[Transition, ...]] = Field(default_factory=dict)
    pauses: Pauses = Pauses()
    prompt: PromptPolicy = PromptPolicy()
    questions: tuple[Question, ...] = Field(min_length=1)
    tasks: tuple[Task, ...] = Field(min_length=1)

    def question_ids(self) -> tuple[str, ...]:
        return tuple(q.id for q in self.questions)


def _semantic_issues(study: Study) -> list[StudyIssue]:
    issues: list[StudyIssue] = []
    names = set(study.behaviours)
    if study.first_behaviour not in names:
        issues.append(StudyIssue("first_behaviour", f"unknown behaviour {study.first_behaviour!r}"))
    for source, options in study.transitions.items():
        if source not in names:
            issues.append(StudyIssue(f"transitions.{source}", f"unknown behaviour {source!r}"))
        for i, option in enumerate(options):
            if option.to not in names:
                issues.append(
                    StudyIssue(f"transitions.{source}[{i}].to", f"unknown behaviour {option.to!r}")
                )
    seen_ids: set[str] = set()
    for i, question in enumerate(study.questions):
        if question.id in seen_ids:
            issues.append(
                StudyIssue(f"questions[{i}].id", f"duplicate question id {question.id!r}")
            )
        seen_ids.add(question.id)
        for rating in question.low_ratings:
            if not RATING_MIN <= rating <= RATING_MAX:
                issues.append(
                    StudyIssue(
                        f"questions[{i}].low_ratings",
                        f"rating {rating} is outside {RATING_MIN}-{RATING_MAX}",
                    )
                )
        if set(question.low_ratings) >= set(RATINGS):
            issues.append(
                StudyIssue(
                    f"questions[{i}].low_ratings", "every rating is low: the label says nothing"
                )
            )
    if issues:
        return issues  # the checks below assume a consistent table

    reachable = {study.first_behaviour}
    queue = deque([study.first_behaviour])
    while queue:
        for option in study.transitions.get(queue.popleft(), ()):
            if option.to not in reachable:
                reachable.add(option.to)
                queue.append(option.to)
    for name in study.behaviours:
        if name not in reachable:
            issues.append(
                StudyIssue(
                    f"behaviours.{name}",
                    f"can never be reached from first_behaviour {study.first_behaviour!r}",
                )
            )

    before, after = study.pauses.before_s, study.pauses.after_s
    first = study.behaviours[study.first_behaviour]
    if study.transitions.get(study.first_behaviour) and before >= first.duration_s:
        issues.append(
            StudyIssue(
                "pauses.before_s",
                f"{before} s before the first switch falls at or before the task start "
                f"({study.first_behaviour} lasts {first.duration_s} s)",
            )
        )
    targets = {o.to for options in study.transitions.values() for o in options}
    for name in sorted(targets):
        behaviour = study.behaviours[name]
        if study.transitions.get(name) and after + before >= behaviour.duration_s:
            issues.append(
                StudyIssue(
                    "pauses.after_s",
                    f"the after-pause ({after} s) of the switch into {name!r} falls on or past the "
                    f"before-pause ({before} s) of the next switch: {name} lasts "
                    f"{behaviour.duration_s} s, which must exceed {before + after} s",
                )
            )
    return issues


def _issues_from_validation(error: ValidationError) -> list[StudyIssue]:
    issues = []
    for item in error.errors():
        loc = ""
        for part in item["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        message = item["msg"].removeprefix("Value error, ")
        issues.append(StudyIssue(loc or "(study)", message))
    return issues


def parse_study(text: str, *, source: str = "<study>") -> Study:
    """Parse and validate a study from TOML text; raise StudyError listing every problem."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(source, [StudyIssue("(file)", f"not valid TOML: {exc}")]) from None
    try:
        study = Study.model_validate(data)
    except ValidationError as exc:
        raise StudyError(source, _issues_from_validation(exc)) from None
    issues = _semantic_issues(study)
    if issues:
        raise StudyError(source, issues)
    return study


def default_study_text() -> str:
    return resources.files("protocol").joinpath("default_study.toml").read_text(encoding="utf-8")


def default_study() -> Study:
    return parse_study(default_study_text(), source="default")


def load_study_text(name_or_path: str) -> tuple[str, str]:
    """Return (toml text, source name) for 'default' or a file path."""
    if name_or_path == "default":
        return default_study_text(), "default"
    with open(name_or_path, encoding="utf-8") as handle:
        return handle.read(), name_or_path
