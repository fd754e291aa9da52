"""The errors of the protocol package: one base class, subclasses built from structured fields."""

from __future__ import annotations

from dataclasses import dataclass


class ProtocolError(Exception):
    """Base class of every error raised by `protocol`."""


@dataclass(frozen=True)
class StudyIssue:
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"


class StudyError(ProtocolError):
    """A study file that cannot be used; `issues` lists every problem found, each naming its
    field."""

    def __init__(self, source: str, issues: list[StudyIssue]):
        self.source = source
        self.issues = list(issues)
        lines = "\n".join(f"  {issue}" for issue in self.issues)
        super().__init__(f"invalid study {source}:\n{lines}")


class IllegalEvent(ProtocolError):
    """An event the engine cannot take in its current state. The state is left unchanged.

    `code` is stable (tests and wire errors use it); `reason` is for people.
    """

    def __init__(self, code: str, phase: str, event: str, reason: str):
        self.code = code
        self.phase = phase
        self.event = event
        self.reason = reason
        super().__init__(f"{event} not allowed in phase {phase} ({code}): {reason}")
