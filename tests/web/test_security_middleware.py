"""The hostile-input middlewares (``app.web.security``) driven as ASGI apps, and the limiter.

The middlewares are plain ASGI: here they wrap a tiny echo app and are called with the
scopes and messages a server sends, so the cases a client library will not produce (a
malformed Content-Length, a lifespan scope, headers the app set itself) are reached too.
"""

from __future__ import annotations

import asyncio
import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from fastapi import FastAPI
from starlette.requests import Request
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from app.web import security
from app.web.settings import Settings


class Echo:
    """An ASGI app that reads the whole body and answers with its length (and records the
    scopes it saw); ``headers`` are set on its response."""

    def __init__(self, headers: list[tuple[bytes, bytes]] | None = None) -> None:
        self.headers = headers or []
        self.scopes: list[dict] = []

    async def __call__(self, scope, receive, send) -> None:  # noqa: ANN001
        self.scopes.append(scope)
        if scope["type"] != "http":
            return
        size, more = 0, True
        while more:
            message = await receive()
            size += len(message.get("body", b""))
            more = message.get("more_body", False)
        body = json.dumps({"size": size}).encode()
        await send({"type": "http.response.start", "status": 200, "headers": self.headers})
        await send({"type": "http.response.body", "body": body})


def run_async(coroutine) -> None:  # noqa: ANN001
    """Run ``coroutine`` to its end in a thread of its own: the browser tests' Playwright keeps
    an event loop running in the main thread for the whole session, where asyncio.run refuses."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        pool.submit(asyncio.run, coroutine).result()


def call(
    app, *, method: str = "POST", path: str = "/api/v1/x", chunks=(b"",), headers=(), scheme="http"
) -> dict:  # noqa: ANN001, E501
    """Run one HTTP request through ``app``: the response status, headers and body."""
    scope = {
        "type": "http",
        "method": method,
        "path": path,
        "scheme": scheme,
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers],
    }
    messages = [
        {"type": "http.request", "body": chunk, "more_body": i < len(chunks) - 1}
        for i, chunk in enumerate(chunks)
    ]
    sent: list[dict] = []

    async def receive() -> dict:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        sent.append(message)

    run_async(app(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return {
        "status": start["status"],
        "headers": {k.decode(): v.decode() for k, v in start.get("headers", [])},
        "body": json.loads(body) if body else None,
    }


# --- BodyLimit -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "path", "admin"),
    [
        ("POST", "/api/v1/admin/studies", True),
        ("PATCH", "/api/v1/admin/studies/my-study", True),
        ("GET", "/api/v1/studies/my-study", False),
        ("POST", "/api/v1/admin/studies/my-study/close", False),
        ("POST", "/api/v1/studies", True),  # the old paths (app.web.admin.api.OLD_PATHS)
        ("PATCH", "/api/v1/studies/my-study", True),
        ("POST", "/api/v1/studies/my-study/close", False),
        ("POST", "/api/v1/studies/my-study/participants", False),
        ("POST", "/api/v1/participant/answers", False),
        ("POST", "/admin/studies/new", True),
        ("GET", "/admin", True),
        ("POST", "/administrator", True),  # the prefix is what counts
        ("POST", "/s/admin", False),
    ],
)
def test_the_body_limit_of_each_route(method: str, path: str, admin: bool) -> None:
    limit = security.BodyLimit(Echo(), api_limit=100, admin_limit=5000)
    assert limit.limit_for(method, path) == (5000 if admin else 100)


def test_a_declared_length_over_the_limit_is_refused_before_the_app_runs() -> None:
    echo = Echo()
    app = security.BodyLimit(echo, api_limit=10, admin_limit=1000)
    response = call(app, chunks=(b"x" * 11,), headers=[("Content-Length", "11")])
    assert response["status"] == 413 and echo.scopes == []
    assert response["body"] == {"detail": "request body too large: the limit is 10 bytes"}
    assert response["headers"]["content-type"] == "application/json"
    assert int(response["headers"]["content-length"]) == len(json.dumps(response["body"]))


def test_a_body_at_the_limit_passes_whole() -> None:
    app = security.BodyLimit(Echo(), api_limit=10, admin_limit=1000)
    response = call(app, chunks=(b"12345", b"67890"), headers=[("Content-Length", "10")])
    assert response == {"status": 200, "headers": {}, "body": {"size": 10}}


@pytest.mark.parametrize("length", [None, "not-a-number", "3"])
def test_a_streamed_body_is_counted_whatever_its_header_says(length: str | None) -> None:
    """No, a malformed or an understated Content-Length: the bytes are counted as they come."""
    app = security.BodyLimit(Echo(), api_limit=10, admin_limit=1000)
    headers = [] if length is None else [("Content-Length", length)]
    with pytest.raises(security.BodyTooLarge) as caught:
        call(app, chunks=(b"123456", b"789012"), headers=headers)
    assert caught.value.status_code == 413 and "limit is 10 bytes" in caught.value.detail
    assert call(app, chunks=(b"1234", b"5678"), headers=headers)["body"] == {"size": 8}


def test_the_admin_limit_applies_to_study_configurations() -> None:
    app = security.BodyLimit(Echo(), api_limit=10, admin_limit=100)
    body = (b"x" * 60,)
    assert call(app, path="/api/v1/studies", chunks=body)["body"] == {"size": 60}
    with pytest.raises(security.BodyTooLarge):
        call(app, path="/api/v1/participant/consent", chunks=body)


def test_non_http_scopes_pass_through_the_body_limit_and_the_headers() -> None:
    echo = Echo()
    app = security.SecurityHeaders(security.BodyLimit(echo, api_limit=1, admin_limit=1))

    async def nothing() -> dict:
        return {"type": "lifespan.startup"}

    async def ignore(message: dict) -> None:  # noqa: ARG001
        return None

    run_async(app({"type": "lifespan"}, nothing, ignore))
    assert echo.scopes == [{"type": "lifespan"}]


# --- SecurityHeaders -------------------------------------------------------------------------


def test_every_security_header_is_added_and_hsts_only_over_https() -> None:
    app = security.SecurityHeaders(Echo())
    plain = call(app, method="GET")["headers"]
    for name, value in security.SECURITY_HEADERS.items():
        assert plain[name] == value
    assert "strict-transport-security" not in plain
    https = call(app, method="GET", scheme="https")["headers"]
    assert https["strict-transport-security"] == security.HSTS


def test_a_header_the_app_set_itself_is_kept() -> None:
    own = [(b"X-Frame-Options", b"SAMEORIGIN"), (b"content-security-policy", b"default-src *")]
    response = call(security.SecurityHeaders(Echo(own)), method="GET")
    headers = response["headers"]
    assert headers["X-Frame-Options"] == "SAMEORIGIN" and "x-frame-options" not in headers
    assert headers["content-security-policy"] == "default-src *"
    assert headers["x-content-type-options"] == "nosniff"  # the others are still added


def test_the_policy_allows_no_inline_code_nor_framing() -> None:
    csp = security.CONTENT_SECURITY_POLICY
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";") if d.strip())
    assert directives["script-src"] == "'self'" and directives["style-src"] == "'self'"
    assert directives["frame-ancestors"] == "'none'" and directives["object-src"] == "'none'"
    assert "unsafe" not in csp


# --- LoginLimiter ----------------------------------------------------------------------------


def test_the_limiter_forgets_the_oldest_client_beyond_its_bound() -> None:
    limiter = security.LoginLimiter(max_failures=1, window_s=60, clock=lambda: 0.0, max_clients=3)
    for client in ("a", "b", "c"):
        limiter.failed(client)
    assert all(limiter.retry_after(c) is not None for c in ("a", "b", "c"))
    limiter.failed("d")  # a flood of addresses cannot grow the table without bound
    assert limiter.retry_after("a") is None
    assert all(limiter.retry_after(c) is not None for c in ("b", "c", "d"))


def test_a_repeat_offender_moves_to_the_back_of_the_eviction_queue() -> None:
    limiter = security.LoginLimiter(max_failures=2, window_s=60, clock=lambda: 0.0, max_clients=2)
    limiter.failed("a")
    limiter.failed("b")
    limiter.failed("a")  # a again: b is now the oldest
    limiter.failed("c")
    assert limiter.retry_after("a") == 61 and limiter.retry_after("b") is None


def test_retry_after_counts_from_the_oldest_failure_in_the_window() -> None:
    now = [0.0]
    limiter = security.LoginLimiter(max_failures=3, window_s=100, clock=lambda: now[0])
    for t in (0.0, 10.0, 20.0):
        now[0] = t
        limiter.failed("x")
    assert limiter.retry_after("x") == 81  # the first failure leaves the window at 100
    now[0] = 99.5
    assert limiter.retry_after("x") == 1  # never 0: "try again in 0 s" is no answer
    now[0] = 100.0
    assert limiter.retry_after("x") is None  # two failures left in the window
    limiter.failed("x")
    assert limiter.retry_after("x") == 11


def test_a_request_without_a_client_address_counts_as_unknown() -> None:
    with_client = Request({"type": "http", "headers": [], "client": ("10.0.0.7", 5000)})
    without = Request({"type": "http", "headers": []})
    assert security.LoginLimiter.client_of(with_client) == "10.0.0.7"
    assert security.LoginLimiter.client_of(without) == "unknown"


# --- the query database policy and install ---------------------------------------------------


def test_query_db_folders_come_from_the_path_list(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    listed = os.pathsep.join([str(a), " ", "", str(b)])
    policy = security.query_db_policy(Settings(query_db_dirs=listed, max_query_db_bytes=1234))
    assert policy.dirs == (a.resolve(), b.resolve()) and policy.max_bytes == 1234


def test_without_folders_development_allows_anywhere_and_production_the_data_folder() -> None:
    dev = security.query_db_policy(Settings(environment="development", max_query_db_bytes=99))
    assert dev.dirs is None and dev.max_bytes == 99
    prod = security.query_db_policy(
        Settings(environment="production", secret_key="a-real-secret-value")
    )
    assert prod.dirs == (Path("data").resolve(),)


def _middleware(app: FastAPI) -> list[type]:
    return [m.cls for m in app.user_middleware]


def test_install_adds_the_limiter_and_the_middlewares_in_order() -> None:
    app = FastAPI()
    settings = Settings(login_max_failures=7, login_window_seconds=42)
    security.install(app, settings)
    limiter = app.state.login_limiter
    assert (limiter.max_failures, limiter.window_s) == (7, 42)
    # outermost first: the headers wrap the body limit, so a 413 carries them too
    assert _middleware(app) == [security.SecurityHeaders, security.BodyLimit]


def test_install_trusts_forwarded_headers_only_from_named_proxies() -> None:
    app = FastAPI()
    security.install(app, Settings(forwarded_allow_ips="10.0.0.1, 10.0.0.2"))
    assert _middleware(app)[0] is ProxyHeadersMiddleware
    proxy = app.user_middleware[0]
    assert proxy.kwargs["trusted_hosts"] == ["10.0.0.1", "10.0.0.2"]
