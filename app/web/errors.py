"""One place that turns domain errors into JSON (for /api) or the error page (for HTML)."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from jinja2 import TemplateNotFound
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException

from app.study.errors import StudyError


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/")


BUSY_MESSAGE = "The server is busy; please retry"
UNSTORABLE_MESSAGE = "The request contains a value the database cannot store (e.g. a NUL character)"
BUSY_RETRY_AFTER_S = 2
# The database is locked, down or out of connections: a retry will likely succeed. (Integrity
# errors are not here: they are a conflict, not a busy server.)
UNAVAILABLE = (
    sa_exc.OperationalError,
    sa_exc.InterfaceError,
    sa_exc.DisconnectionError,
    sa_exc.TimeoutError,
)


def error_response(
    request: Request, status: int, message: str, headers: dict[str, str] | None = None
) -> Response:
    """The JSON error ``{"detail": message}`` for /api, else the rendered error page."""
    if _wants_json(request):
        return JSONResponse({"detail": message}, status_code=status, headers=headers)
    templates = request.app.state.templates
    context = {"status": status, "message": message}
    try:
        return templates.TemplateResponse(
            request, "error.html", context, status_code=status, headers=headers
        )
    except TemplateNotFound:
        return PlainTextResponse(f"{status}: {message}", status_code=status, headers=headers)


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err.get("loc", ()) if x != "body") or "body"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "invalid request: " + "; ".join(parts)


ERROR_SCHEMA = {
    "title": "Error",
    "type": "object",
    "properties": {"detail": {"type": "string", "title": "Detail"}},
    "required": ["detail"],
}


def _openapi_with_string_errors(app: FastAPI) -> None:
    """Make the documented 422 body what ``_validation`` returns: ``{"detail": "<message>"}``."""
    default = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = default()
            schema.get("components", {}).get("schemas", {})["HTTPValidationError"] = ERROR_SCHEMA
        return app.openapi_schema

    app.openapi = openapi


def install(app: FastAPI) -> None:
    """Register the exception handlers on ``app`` (and document their error body)."""
    _openapi_with_string_errors(app)

    @app.exception_handler(StudyError)
    def _study_error(request: Request, exc: StudyError) -> Response:
        return error_response(request, exc.status, exc.detail)

    def _unavailable(request: Request, _exc: Exception) -> Response:
        # The session dependency has already rolled the request's transaction back.
        headers = {"Retry-After": str(BUSY_RETRY_AFTER_S)}
        return error_response(request, 503, BUSY_MESSAGE, headers)

    for kind in UNAVAILABLE:
        app.add_exception_handler(kind, _unavailable)

    @app.exception_handler(sa_exc.DataError)
    def _unstorable(request: Request, _exc: Exception) -> Response:
        # E.g. a NUL character, which PostgreSQL text cannot hold (SQLite stores it). The
        # session dependency has rolled back, so nothing of the request is stored.
        return error_response(request, 422, UNSTORABLE_MESSAGE)

    @app.exception_handler(RequestValidationError)
    def _validation(request: Request, exc: RequestValidationError) -> Response:
        return error_response(request, 422, _validation_message(exc))

    @app.exception_handler(HTTPException)
    def _http(request: Request, exc: HTTPException) -> Response:
        if _wants_json(request) or exc.status_code < 400:
            return JSONResponse({"detail": exc.detail}, exc.status_code, headers=exc.headers)
        return error_response(request, exc.status_code, str(exc.detail))


__all__ = ["install", "error_response", "HTMLResponse"]
