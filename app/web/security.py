"""Hostile-input defences of the web layer: security headers, body size limits, proxy trust and
the login rate limiter (docs/security.md).

The middlewares are plain ASGI, so they see every response (pages, API, static files, errors)
and refuse an oversized body before any route parses it.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from pathlib import Path

from fastapi import FastAPI, Request
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from app.study.learning.runtime import QueryDbPolicy
from app.web.settings import Settings

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "object-src 'none'; base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
)
SECURITY_HEADERS = {
    "content-security-policy": CONTENT_SECURITY_POLICY,
    "x-content-type-options": "nosniff",
    "referrer-policy": "same-origin",
    "x-frame-options": "DENY",
    "permissions-policy": "camera=(), microphone=(), geolocation=(), payment=(), usb=()",
    "cross-origin-opener-policy": "same-origin",
}
HSTS = "max-age=31536000; includeSubDomains"
# Admin routes that take a whole study configuration (four texts of up to 20 000 characters),
# at their path and at its old alias (app.web.admin.api.OLD_PATHS).
ADMIN_BODY_ROUTES = re.compile(r"^/api/v1(/admin)?/studies(/[^/]+)?$")


class SecurityHeaders:
    """Add the security headers to every HTTP response; HSTS only when served over https."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.headers = [(k.encode(), v.encode()) for k, v in SECURITY_HEADERS.items()]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = list(self.headers)
        if scope.get("scheme") == "https":  # HSTS over plain http is ignored, and misleading
            extra.append((b"strict-transport-security", HSTS.encode()))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {name.lower() for name, _ in message.get("headers", [])}
                added = [(k, v) for k, v in extra if k not in present]
                message = {**message, "headers": [*message.get("headers", []), *added]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


class BodyTooLarge(HTTPException):
    """A request body above the route's limit (raised while the body is being read)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body too large: the limit is {limit} bytes")


class BodyLimit:
    """Refuse request bodies above the limit with 413, by Content-Length or while streaming."""

    def __init__(self, app: ASGIApp, *, api_limit: int, admin_limit: int) -> None:
        self.app = app
        self.api_limit = api_limit
        self.admin_limit = admin_limit

    def limit_for(self, method: str, path: str) -> int:
        """The byte limit of a request: larger for the dashboard and study configurations."""
        if path.startswith("/admin") or (
            method in ("POST", "PATCH") and ADMIN_BODY_ROUTES.match(path)
        ):
            return self.admin_limit
        return self.api_limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope["method"], scope["path"])
        length = _content_length(scope)
        if length is not None and length > limit:
            await _send_too_large(send, limit)
            return
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)  # FastAPI re-raises it; errors.py renders it
            return message

        await self.app(scope, limited_receive, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


async def _send_too_large(send: Send, limit: int) -> None:
    body = json.dumps({"detail": BodyTooLarge(limit).detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": 413, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class LoginLimiter:
    """Failed admin credentials per client address in a sliding window, in memory (per
    process): the login form's passwords and the API's Bearer tokens count alike."""

    @staticmethod
    def client_of(request: Request) -> str:
        """The client address the limiter counts (X-Forwarded-For only from trusted proxies,
        applied by the proxy-headers middleware)."""
        return request.client.host if request.client else "unknown"

    def __init__(
        self,
        *,
        max_failures: int,
        window_s: float,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = 10_000,
    ) -> None:
        self.max_failures = max_failures
        self.window_s = window_s
        self.clock = clock
        self.max_clients = max_clients
        self._failures: OrderedDict[str, deque[float]] = OrderedDict()
        self._guard = threading.Lock()

    def retry_after(self, client: str) -> int | None:
        """Seconds until ``client`` may try again, or None when it may try now."""
        with self._guard:
            times = self._recent(client)
            if len(times) < self.max_failures:
                return None
            return max(1, int(times[0] + self.window_s - self.clock()) + 1)

    def failed(self, client: str) -> None:
        """Record a failed attempt of ``client``."""
        with self._guard:
            times = self._recent(client)
            times.append(self.clock())
            self._failures[client] = times
            self._failures.move_to_end(client)
            while len(self._failures) > self.max_clients:  # bounded memory under a flood
                self._failures.popitem(last=False)

    def succeeded(self, client: str) -> None:
        """Forget the failures of ``client`` after a successful login."""
        with self._guard:
            self._failures.pop(client, None)

    def _recent(self, client: str) -> deque[float]:
        times = self._failures.get(client, deque())
        horizon = self.clock() - self.window_s
        while times and times[0] <= horizon:
            times.popleft()
        return times


def query_db_policy(settings: Settings) -> QueryDbPolicy:
    """The folders and size limit of study query databases (``query_db_dirs``)."""
    dirs = [d for d in settings.query_db_dirs.split(os.pathsep) if d.strip()]
    if not dirs and settings.environment != "production":
        return QueryDbPolicy(None, settings.max_query_db_bytes)
    folders = tuple(Path(d).resolve() for d in dirs or ["data"])  # like the other defaults
    return QueryDbPolicy(folders, settings.max_query_db_bytes)


def install(app: FastAPI, settings: Settings) -> None:
    """Add the middlewares (outermost last: proxy headers, security headers, body limit) and the
    login limiter (``app.state.login_limiter``); the query-database policy is given to
    ``LearningRuntime`` by ``create_app`` (``query_db_policy``)."""
    app.state.login_limiter = LoginLimiter(
        max_failures=settings.login_max_failures, window_s=settings.login_window_seconds
    )
    app.add_middleware(
        BodyLimit, api_limit=settings.max_body_bytes, admin_limit=settings.max_admin_body_bytes
    )
    app.add_middleware(SecurityHeaders)
    if settings.forwarded_allow_ips:  # only a trusted proxy may say "this came over https"
        hosts = [h.strip() for h in settings.forwarded_allow_ips.split(",") if h.strip()]
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=hosts)
