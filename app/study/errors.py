"""Domain exceptions raised by services; the web layer maps each to one HTTP status."""

from __future__ import annotations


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


class UnauthorisedError(StudyError):
    """No valid participant token was presented."""

    status = 401
