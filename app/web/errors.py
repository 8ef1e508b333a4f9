"""One place that turns domain errors into JSON (for /api) or the error page (for HTML)."""

from __future__ import annotations

import threading

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from jinja2 import TemplateNotFound
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException

from app.study import storage
from app.study.config import SETTINGS, label_of
from app.study.errors import InvalidFieldsError, StudyError
from app.study.learning.workers import JobTimeoutError
from app.study.research import monitoring

INTERNAL_MESSAGE = "Internal server error"
MAX_PENDING_RECORDS = 16  # an error storm must not start a thread per request
_pending = threading.BoundedSemaphore(MAX_PENDING_RECORDS)


def _wants_json(request: Request) -> bool:
    """The API and the pages' JSON twins (``….json``) answer errors as JSON."""
    path = request.url.path
    return path.startswith("/api/") or path.endswith(".json")


BUSY_MESSAGE = "The server is busy; please retry"
UNSTORABLE_MESSAGE = "The request contains a value the database cannot store (e.g. a NUL character)"
BUSY_RETRY_AFTER_S = 2
# A full disk, an I/O error, a read-only file (app.study.storage): not "busy"; it lasts until
# an operator acts, and nothing of the request is stored (its transaction rolled back).
STORAGE_MESSAGE = "The server cannot store data right now ({cause}); please retry"
STORAGE_RETRY_AFTER_S = 5
# The database is locked, down or out of connections: a retry will likely succeed. (Integrity
# errors are not here: they are a conflict, not a busy server.)
UNAVAILABLE = (
    JobTimeoutError,  # a learning process hung and was replaced; the update is still pending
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


_busy = {"responses": 0}
_busy_lock = threading.Lock()


def _count_busy() -> None:
    with _busy_lock:
        _busy["responses"] += 1


def busy_responses() -> int:
    """503 answers of this process because the database was locked or unavailable."""
    with _busy_lock:
        return _busy["responses"]


def record_server_error(request: Request, status: int, detail: str) -> None:
    """Count a 5xx response on the monitoring page: a ``ServerError`` row written by a thread
    in a session of its own, so neither a slow nor a broken database can delay or hide the
    error being answered (best effort: dropped when many are pending)."""
    sessions = getattr(request.app.state, "sessions", None)
    if sessions is None or not _pending.acquire(blocking=False):
        return
    params = request.scope.get("path_params") or {}
    slug = params.get("slug") if isinstance(params.get("slug"), str) else None

    def write() -> None:
        try:
            path = request.url.path
            monitoring.record_error(sessions, path=path, status=status, detail=detail, slug=slug)
        finally:
            _pending.release()

    threading.Thread(target=write, name="rdyn-server-error", daemon=True).start()


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(x) for x in err.get("loc", ()) if x != "body") or "body"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "invalid request: " + "; ".join(parts)


def _field_errors(exc: StudyError) -> list[dict[str, str]]:
    """A service's error as ``{"field", "label", "message"}`` per invalid field."""
    if isinstance(exc, InvalidFieldsError):
        return [e.as_json() for e in exc.errors]
    return [{"field": exc.field, "label": label_of(exc.field), "message": exc.detail}]


def _validation_errors(exc: RequestValidationError) -> list[dict[str, str]]:
    """Each problem of a request body as ``{"field", "label", "message"}``: a study setting
    (``config.<name>``, a condition's keys under ``conditions``) named by its form label."""
    out = []
    for err in exc.errors():
        loc = [str(x) for x in err.get("loc", ()) if x != "body"]
        if len(loc) >= 2 and loc[0] == "config" and loc[1] in SETTINGS:
            field, rest = loc[1], loc[2:] if loc[1] in ("conditions", "prior_from") else []
        else:
            field, rest = ".".join(loc) or "body", []
        message = err.get("msg", "invalid")
        where = ".".join(rest)
        out.append(
            {
                "field": field,
                "label": label_of(field),
                "message": f"{where}: {message}" if where else message,
            }
        )
    return out


ERROR_SCHEMA = {
    "title": "Error",
    "type": "object",
    "properties": {
        "detail": {"type": "string", "title": "Detail"},
        "errors": {
            "type": "array",
            "title": "Errors",
            "description": "every invalid field at once (a study's form label as label)",
            "items": {
                "type": "object",
                "properties": {k: {"type": "string"} for k in ("field", "label", "message")},
            },
        },
    },
    "required": ["detail"],
}


def _openapi_with_string_errors(app: FastAPI) -> None:
    """Make the documented 422 body what ``_validation`` returns: ``{"detail", "errors"}``."""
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
        if exc.field and _wants_json(request):  # the API lists the invalid fields
            body = {"detail": exc.detail, "errors": _field_errors(exc)}
            return JSONResponse(body, status_code=exc.status)
        return error_response(request, exc.status, exc.detail)

    def _unavailable(request: Request, exc: Exception) -> Response:
        # The session dependency has already rolled the request's transaction back.
        cause = storage.storage_failure(exc)
        if cause is not None:
            return _unstorable_now(request, cause)
        # Counted in this process only (the heartbeat reports it): writing a row into the
        # database that is busy or down would wait on it, and would write in a request that
        # must change nothing.
        _count_busy()
        headers = {"Retry-After": str(BUSY_RETRY_AFTER_S)}
        return error_response(request, 503, BUSY_MESSAGE, headers)

    def _unstorable_now(request: Request, cause: str) -> Response:
        # Counted and kept in this process (the monitoring page shows it); the error row is
        # stored by the heartbeat once the database takes writes again.
        slug = (request.scope.get("path_params") or {}).get("slug")
        backlog = monitoring.backlog_of(request.app.state.engine)
        backlog.storage_failure(path=request.url.path, cause=cause, slug=slug)
        headers = {"Retry-After": str(STORAGE_RETRY_AFTER_S)}
        return error_response(request, 503, STORAGE_MESSAGE.format(cause=cause), headers)

    for kind in UNAVAILABLE:
        app.add_exception_handler(kind, _unavailable)

    @app.exception_handler(sa_exc.DataError)
    def _unstorable(request: Request, _exc: Exception) -> Response:
        # E.g. a NUL character, which PostgreSQL text cannot hold (SQLite stores it); the
        # request checks of app/web/storable.py refuse those first, on every backend, naming
        # the field; this stays for anything else a database refuses. The session dependency
        # has rolled back, so nothing of the request is stored.
        return error_response(request, 422, UNSTORABLE_MESSAGE)

    @app.exception_handler(Exception)
    def _internal(request: Request, exc: Exception) -> Response:
        # Starlette's ServerErrorMiddleware calls this for any unhandled exception (and
        # re-raises it for the server's log afterwards).
        record_server_error(request, 500, f"{type(exc).__name__}: {exc}"[:2000])
        return error_response(request, 500, INTERNAL_MESSAGE)

    @app.exception_handler(RequestValidationError)
    def _validation(request: Request, exc: RequestValidationError) -> Response:
        if _wants_json(request):
            body = {"detail": _validation_message(exc), "errors": _validation_errors(exc)}
            return JSONResponse(body, status_code=422)
        return error_response(request, 422, _validation_message(exc))

    @app.exception_handler(HTTPException)
    def _http(request: Request, exc: HTTPException) -> Response:
        if exc.status_code >= 500:
            record_server_error(request, exc.status_code, str(exc.detail))
        if _wants_json(request) or exc.status_code < 400:
            return JSONResponse({"detail": exc.detail}, exc.status_code, headers=exc.headers)
        return error_response(request, exc.status_code, str(exc.detail))


__all__ = ["install", "error_response", "HTMLResponse"]
