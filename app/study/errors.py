"""Domain exceptions raised by services; the web layer maps each to one HTTP status."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


class StudyError(Exception):
    """Base class: a request the study cannot honour, with a message for the participant."""

    status = 400

    def __init__(self, detail: str, *, field: str | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field  # the input it is about (a study setting, "slug", ...), if one


class NotFoundError(StudyError):
    """The study, participant or item does not exist."""

    status = 404


class ConflictError(StudyError):
    """The request contradicts what is already recorded (e.g. a different answer)."""

    status = 409


class OutOfTurnError(StudyError):
    """The request is valid in general but not at the participant's current step."""

    status = 409


class BadInputError(StudyError):
    """The request is well formed JSON but its content is invalid."""

    status = 422


@dataclass(frozen=True)
class FieldError:
    """One invalid input: its field (a setting, "slug", ...), the label people know it by and
    what is wrong with it (``problem``: a phrase such as "must be between 1 and 1000")."""

    field: str
    label: str
    problem: str
    conflict: bool = False  # contradicts what is recorded (a taken slug), not bad in itself

    @property
    def message(self) -> str:
        """The problem with both names: the label people know and the key the API takes."""
        return f"{self.label} ({self.field}): {self.problem}"

    def as_json(self) -> dict[str, str]:
        """The error as the API lists it."""
        return {"field": self.field, "label": self.label, "message": self.problem}


class InvalidFieldsError(BadInputError):
    """Some inputs are invalid: every one of them, reported at once."""

    def __init__(self, errors: Sequence[FieldError]) -> None:
        if not errors:
            raise ValueError("InvalidFieldsError needs at least one FieldError")
        super().__init__("; ".join(e.message for e in errors), field=errors[0].field)
        self.errors = tuple(errors)


class UnauthorisedError(StudyError):
    """No valid participant token was presented."""

    status = 401
