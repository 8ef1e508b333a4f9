"""Admin authentication: the admin token, the dashboard session cookie and CSRF tokens.

The API takes ``Authorization: Bearer <admin token>``; the dashboard logs in with the token as
its password and then carries a signed session cookie (``rdyn_admin``). Tokens are compared as
SHA-256 digests with ``hmac.compare_digest``, so neither their length nor content leaks through
timing. The interface of this module (the names in ``__all__``) is stable: the dashboard pages
depend on it.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from pathlib import Path
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, HTTPException, Request, Response
from itsdangerous import BadSignature, URLSafeTimedSerializer

from app.web.settings import Settings

SESSION_COOKIE = "rdyn_admin"
SESSION_MAX_AGE = 12 * 3600  # seconds
SESSION_SALT = "rdyn-admin-session"
CSRF_FIELD = "csrf_token"
LOGIN_PATH = "/admin/login"

__all__ = [
    "AdminDep",
    "AdminPageDep",
    "CSRF_FIELD",
    "CSRF_HEADER",
    "SESSION_COOKIE",
    "check_login_password",
    "csrf_token",
    "ensure_admin_token",
    "login_session",
    "logout_session",
    "require_admin",
    "require_admin_page",
    "session_id",
    "verify_cookie_write",
    "verify_csrf",
]


def ensure_admin_token(settings: Settings) -> str:
    """Return ``settings.admin_token``, else the token in the token file (created if missing)."""
    if settings.admin_token:
        return settings.admin_token
    path = Path(settings.admin_token_file)
    if path.exists() and path.read_text().strip():
        return path.read_text().strip()
    path.parent.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(32)
    # created with mode 0600 (never readable by others, not even for a moment)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(token + "\n")
    path.chmod(0o600)  # an existing empty file keeps its mode otherwise
    return token


def _digest(value: str) -> bytes:
    return hashlib.sha256(value.encode()).digest()


def _token_matches(settings: Settings, presented: str) -> bool:
    expected = settings.admin_token
    return bool(expected) and hmac.compare_digest(_digest(presented), _digest(expected))


def check_login_password(settings: Settings, password: str) -> bool:
    """Whether the login form's password is the admin token (constant-time comparison)."""
    return _token_matches(settings, password or "")


def _serializer(settings: Settings) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(settings.secret_key, salt=SESSION_SALT)


def _token_fingerprint(settings: Settings) -> str:
    # sessions die when the admin token changes
    return hashlib.sha256(b"session:" + settings.admin_token.encode()).hexdigest()[:16]


def login_session(response: Response, settings: Settings, *, request: Request | None = None) -> str:
    """Set a new signed admin session cookie on ``response``; return its session id.

    The cookie is HttpOnly, SameSite=Strict, lasts 12 h, and is Secure when the request came
    over https (or ``cookie_secure`` is set).
    """
    sid = secrets.token_urlsafe(16)
    value = _serializer(settings).dumps({"sid": sid, "fp": _token_fingerprint(settings)})
    secure = settings.cookie_secure or (request is not None and request.url.scheme == "https")
    response.set_cookie(
        SESSION_COOKIE,
        value,
        max_age=SESSION_MAX_AGE,
        httponly=True,
        samesite="strict",
        secure=secure,
        path="/",
    )
    return sid


def logout_session(response: Response) -> None:
    """Delete the admin session cookie."""
    response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict")


def session_id(request: Request) -> str | None:
    """The id of the request's valid (signed, unexpired, current-token) admin session, or None."""
    raw = request.cookies.get(SESSION_COOKIE)
    if not raw:
        return None
    settings: Settings = request.app.state.settings
    try:
        data = _serializer(settings).loads(raw, max_age=SESSION_MAX_AGE)
    except BadSignature:  # includes SignatureExpired
        return None
    if not isinstance(data, dict) or data.get("fp") != _token_fingerprint(settings):
        return None
    sid = data.get("sid")
    return sid if isinstance(sid, str) else None


def csrf_token(request: Request) -> str:
    """The CSRF token of the request's admin session (HMAC of the session id); "" without one.

    Put it in every dashboard form as ``<input type="hidden" name="csrf_token">``.
    """
    sid = session_id(request)
    if sid is None:
        return ""
    key = request.app.state.settings.secret_key.encode()
    return hmac.new(key, b"csrf:" + sid.encode(), hashlib.sha256).hexdigest()


def verify_csrf(request: Request, token: str | None) -> None:
    """Raise 403 unless ``token`` is the CSRF token of the request's valid admin session."""
    expected = csrf_token(request)
    if not expected or not token or not hmac.compare_digest(expected, token):
        raise HTTPException(403, "invalid or missing CSRF token; reload the page")


def _bearer(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    return None


def is_admin(request: Request) -> bool:
    """Whether the request carries the admin token as a Bearer header or a valid session."""
    token = _bearer(request)
    if token is not None:
        return _token_matches(request.app.state.settings, token)
    return session_id(request) is not None


SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
CSRF_HEADER = "x-csrf-token"


def _request_origin(request: Request) -> str:
    """``scheme://host[:port]`` of the request as this server sees it (behind trusted proxies,
    the forwarded scheme)."""
    return f"{request.url.scheme}://{request.url.netloc}".lower()


def is_same_origin(request: Request) -> bool:
    """Whether the browser says the request comes from a page of this site.

    ``Sec-Fetch-Site: same-origin`` (every current browser sends it), else an ``Origin``
    header equal to this server's origin. Neither header (not a browser, or a very old one)
    is not proof of anything, so it is False.
    """
    site = request.headers.get("sec-fetch-site")
    if site is not None:
        return site == "same-origin"
    origin = request.headers.get("origin")
    return origin is not None and origin.lower() == _request_origin(request)


def verify_cookie_write(request: Request) -> None:
    """Raise 403 unless a state-changing request authenticated by the admin cookie is
    same-origin or carries the session's CSRF token in ``X-CSRF-Token`` (cross-site request
    forgery: the cookie alone proves nothing about who sent the request)."""
    if request.method in SAFE_METHODS:
        return
    header = request.headers.get(CSRF_HEADER)
    expected = csrf_token(request)
    if header and expected and hmac.compare_digest(expected, header):
        return
    if is_same_origin(request):
        return
    raise HTTPException(
        403,
        "cross-site request refused: send 'Authorization: Bearer <admin token>', or the "
        "session's CSRF token as 'X-CSRF-Token', from a page of this site",
    )


def require_admin(request: Request) -> None:
    """Dependency of admin API routes: 401 without credentials, 403 with wrong ones.

    A Bearer header must be the admin token (a participant's token is 403; failures count in
    the admin rate limiter, shared with the login form). Without a header a valid admin
    session cookie is accepted, for state changes only from this site (``verify_cookie_write``).
    """
    token = _bearer(request)
    if token is not None:
        _check_bearer(request, token)
        return
    if session_id(request) is None:
        raise HTTPException(
            401,
            "admin authentication required: send 'Authorization: Bearer <admin token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    verify_cookie_write(request)


def _check_bearer(request: Request, token: str) -> None:
    settings = request.app.state.settings
    limiter = getattr(request.app.state, "login_limiter", None)
    if limiter is None:  # an app without the security middlewares (unit tests of this module)
        if not _token_matches(settings, token):
            raise HTTPException(403, "this token does not grant admin access")
        return
    client = limiter.client_of(request)
    wait = limiter.retry_after(client)
    if wait is not None:
        raise HTTPException(
            429,
            f"Too many failed admin credentials; try again in {wait} s",
            headers={"Retry-After": str(wait)},
        )
    if not _token_matches(settings, token):
        limiter.failed(client)
        raise HTTPException(403, "this token does not grant admin access")
    limiter.succeeded(client)


def require_admin_page(request: Request) -> None:
    """Dependency of dashboard pages: redirect (303) to the login page without a valid session."""
    if session_id(request) is not None:
        return
    target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    location = f"{LOGIN_PATH}?next={quote(target, safe='')}"
    raise HTTPException(303, "log in first", headers={"Location": location})


AdminDep = Annotated[None, Depends(require_admin)]
AdminPageDep = Annotated[None, Depends(require_admin_page)]
