"""Hostile input and access (issue 6): headers, size limits, tokens, cookies, login rate limit,
escaping, and a clear 503 when the database is locked or unavailable (docs/security.md)."""

from __future__ import annotations

import base64
import csv
import io
import os
import re
import sqlite3
from dataclasses import replace
from pathlib import Path

import pytest
from sqlalchemy import event
from sqlalchemy.exc import OperationalError

from app.study.db import make_engine, make_sessionmaker
from app.study.session import participants
from app.web import security
from app.web.app import create_app
from app.web.settings import ROOT
from tests.web.helpers import ADMIN, SLUG, Participant, admin_login

# These two read the SQLite file and its WAL directly or use SQLite PRAGMAs; on the PostgreSQL
# run of the suite (RDYN_TEST_DATABASE_URL) the rest of this file still runs.
SQLITE_ONLY = pytest.mark.skipif(
    os.environ.get("RDYN_TEST_DATABASE_URL", "").startswith("postgresql"),
    reason="inspects the SQLite file / SQLite PRAGMAs; covered by the SQLite run",
)

XSS = ["<script>alert(1)</script>", '"><img src=x onerror=alert(1)>']


def app_of(env, **changes: object):  # noqa: ANN001, ANN201
    """A second app on ``env``'s database with changed settings."""
    return create_app(replace(env.app.state.settings, **changes))


# --- headers -------------------------------------------------------------------------------


def test_every_response_carries_the_security_headers(env) -> None:  # noqa: ANN001
    client = env.client()
    for path in ["/", f"/s/{SLUG}", "/api/v1/studies", "/static/js/api.js", "/nope", "/admin"]:
        response = client.get(path, follow_redirects=False)
        csp = response.headers["content-security-policy"]
        assert "script-src 'self';" in csp and "unsafe-inline" not in csp, path
        assert "frame-ancestors 'none'" in csp and "object-src 'none'" in csp
        assert response.headers["x-content-type-options"] == "nosniff"
        assert response.headers["x-frame-options"] == "DENY"
        assert response.headers["referrer-policy"] == "same-origin"
        assert response.headers["cross-origin-opener-policy"] == "same-origin"
        assert "camera=()" in response.headers["permissions-policy"]
        assert "strict-transport-security" not in response.headers  # plain http


def test_hsts_only_over_https_and_forwarded_proto_only_from_trusted_proxies(env) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    with TestClient(env.app, base_url="https://testserver") as https:
        assert "max-age=" in https.get("/").headers["strict-transport-security"]
    forwarded = {"X-Forwarded-Proto": "https"}
    assert "strict-transport-security" not in env.client().get("/", headers=forwarded).headers
    with TestClient(app_of(env, forwarded_allow_ips="testclient")) as behind_proxy:
        response = behind_proxy.get("/", headers=forwarded)
        assert "strict-transport-security" in response.headers
        assert "strict-transport-security" not in behind_proxy.get("/").headers


INLINE = [
    (re.compile(r"<script(?![^>]*\bsrc=)[^>]*>", re.I), "inline <script>"),
    (re.compile(r"\sstyle\s*=", re.I), "style= attribute"),
    (re.compile(r"\son[a-z]+\s*=", re.I), "on*= handler"),
    (re.compile(r"javascript:", re.I), "javascript: URL"),
]


def test_templates_need_no_inline_script_or_style() -> None:
    for template in sorted((ROOT / "templates").rglob("*.html")):
        text = template.read_text()
        for pattern, what in INLINE:
            assert not pattern.search(text), f"{template.relative_to(ROOT)}: {what}"


def test_rendered_pages_need_no_inline_script_or_style(env) -> None:  # noqa: ANN001
    client = env.client()
    p = Participant(client, "inline-check")
    p.to_learning()
    p.answer_current()
    assert admin_login(client).status_code == 303
    pages = ["/", f"/s/{SLUG}", "/admin", f"/admin/studies/{SLUG}", f"/admin/participants/{p.id}"]
    pages += ["/admin/studies/new", "/admin/login"]
    for path in pages:
        response = client.get(path)
        assert response.status_code == 200, path
        for pattern, what in INLINE:
            assert not pattern.search(response.text), f"{path}: {what}"


# --- size limits ---------------------------------------------------------------------------


def test_oversized_bodies_are_413_before_parsing(env) -> None:  # noqa: ANN001
    client = env.client()
    p = Participant(client)
    p.to_learning()
    before = env.counts()
    big = {"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 1, "events": ["x" * 300_000]}
    response = p.post("answers", big)
    assert response.status_code == 413
    assert response.json()["detail"] == "request body too large: the limit is 262144 bytes"

    def chunks():  # no Content-Length: the limit is counted while the body streams in
        yield b'{"agree": true, "pad": "'
        for _ in range(40):
            yield b"y" * 10_000
        yield b'"}'

    streamed = client.post("/api/v1/participant/consent", content=chunks(), headers=p.headers)
    assert streamed.status_code == 413
    assert "too large" in streamed.json()["detail"]
    assert env.counts() == before
    assert p.state()["phase"] == "learning"


def test_study_configurations_get_the_larger_admin_limit(env, query_db_path) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    config = {k: "é" * 20_000 for k in ("consent_text", "instructions_text", "declined_text")}
    body = {
        "slug": "long",
        "name": "Long texts",
        "config": {**config, "query_db": str(query_db_path)},
    }
    with TestClient(app_of(env, max_body_bytes=10_000)) as client:  # 120 kB body
        assert client.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 201
        join = client.post(
            f"/api/v1/studies/{SLUG}/participants",
            json={"params": {"x": "y" * 400} | {f"k{i}": "v" * 400 for i in range(40)}},
        )
        assert join.status_code == 413
    with TestClient(app_of(env, max_admin_body_bytes=10_000)) as limited:
        body["slug"] = "long2"
        assert limited.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 413


def test_query_db_must_be_in_the_data_folder_and_small_enough(env, query_db_path, tmp_path) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    body = {"slug": "s2", "name": "Second", "config": {"query_db": str(query_db_path)}}
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    with TestClient(app_of(env, query_db_dirs=str(elsewhere))) as client:
        response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
        assert response.status_code == 422
        assert "outside the data folder" in response.json()["detail"]
        sneaky = {**body, "config": {"query_db": f"{elsewhere}/../{query_db_path.name}"}}
        assert client.post("/api/v1/admin/studies", json=sneaky, headers=ADMIN).status_code == 422
    folder = str(query_db_path.parent)
    with TestClient(app_of(env, query_db_dirs=folder, max_query_db_bytes=1000)) as client:
        response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)
        assert response.status_code == 422
        assert "above the limit of 1000" in response.json()["detail"]
    with TestClient(app_of(env, query_db_dirs=folder)) as client:
        assert client.post("/api/v1/admin/studies", json=body, headers=ADMIN).status_code == 201


def test_special_files_and_long_names_as_query_db_are_422_at_once(env, tmp_path) -> None:  # noqa: ANN001
    """Issue 11 item 5: a FIFO blocked the request in open(); long names were a 500. The env's
    app is in development-like mode (no data folder), so the checks hold there too."""
    fifo = tmp_path / "queries.npz"
    os.mkfifo(fifo)
    cases = {
        str(fifo): "not a regular file",
        str(tmp_path): "not a regular file",
        "/dev/zero": "not a regular file",
        "x" * 5000: "1 to 1024 characters",
        str(tmp_path / ("n" * 300)): "File name too long",
        str(tmp_path / "missing.npz"): "no query database",
        "bad\x00name": "contains a NUL character",  # the one rule for stored text (issue 32)
        "": "query_db",
    }
    client = env.client()
    for path, message in cases.items():
        body = {"slug": "s2", "name": "Second", "config": {"query_db": path}}
        response = client.post("/api/v1/admin/studies", json=body, headers=ADMIN)  # a FIFO: no hang
        assert response.status_code == 422, (path[:50], response.text)
        assert message in response.json()["detail"], response.text
        patch = client.patch(
            f"/api/v1/admin/studies/{SLUG}", json={"config": {"query_db": path}}, headers=ADMIN
        )
        assert patch.status_code == 422, (path[:50], patch.text)
    assert client.get("/api/v1/admin/studies", headers=ADMIN).status_code == 200


def test_production_defaults_to_the_data_folder(env) -> None:  # noqa: ANN001
    settings = replace(env.app.state.settings, environment="production")
    assert security.query_db_policy(settings).dirs == (Path("data").resolve(),)
    assert security.query_db_policy(env.app.state.settings).dirs is None


# --- tokens and cookies --------------------------------------------------------------------


def test_participant_tokens_come_from_secrets_with_at_least_128_bits(env, monkeypatch) -> None:  # noqa: ANN001
    p = Participant(env.client())
    token = p.join.json()["token"]
    assert len(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4))) >= 16
    calls = []
    real = participants.secrets.token_urlsafe
    monkeypatch.setattr(participants.secrets, "token_urlsafe", lambda n: calls.append(n) or real(n))
    Participant(env.client())
    assert calls and all(n >= 16 for n in calls)


@SQLITE_ONLY
def test_no_plaintext_token_is_stored(env) -> None:  # noqa: ANN001
    client = env.client()
    tokens = []
    for i in range(2):
        p = Participant(client, f"plain-{i}")
        tokens.append(p.join.json()["token"])
        p.to_learning()
        p.answer_current()
    tokens.append(Participant(env.client(), "plain-0").join.json()["token"])  # a resume
    env.engine.dispose()
    env.app.state.engine.dispose()
    path = Path(env.url.split(":///", 1)[1])
    raw = b"".join(f.read_bytes() for f in path.parent.glob(path.name + "*"))
    with sqlite3.connect(path) as conn:
        dump = "\n".join(conn.iterdump())
    for token in tokens:
        assert token.encode() not in raw and token not in dump
        assert participants.hash_token(token) in dump  # what is stored instead


def test_admin_credentials_are_compared_in_constant_time(env, monkeypatch) -> None:  # noqa: ANN001
    from app.web import auth

    calls = []
    real = auth.hmac.compare_digest
    monkeypatch.setattr(auth.hmac, "compare_digest", lambda a, b: calls.append(1) or real(a, b))
    client = env.client()
    assert client.get("/api/v1/admin/studies", headers=ADMIN).status_code == 200
    assert calls
    bad = {"Authorization": "Bearer x"}
    assert client.get("/api/v1/admin/studies", headers=bad).status_code == 403


def test_a_token_reaches_only_its_own_participant_on_every_route(env) -> None:  # noqa: ANN001
    a, b = Participant(env.client(), "iso-a"), Participant(env.client(), "iso-b")
    b_state = b.state()
    steps = [("consent", {"agree": True}), ("advance", {}), ("advance", {"choice": "A"})]
    for path, body in steps:
        assert a.ok(path, body)["phase"] != "consent"
        assert b.state() == b_state
    step = a.state()["step"]
    answer = {"query_index": step["query_index"], "subquery": step["subquery"], "choice": "A"}
    assert a.ok("answers", {**answer, "rt_ms": 10})["phase"] == "learning"
    assert b.state() == b_state
    # B's token cannot answer A's sub-query: B is out of turn, A is unchanged
    a_state = a.state()
    assert b.client.post("/api/v1/participant/answers", json={**answer, "rt_ms": 10},
                         headers=b.headers).status_code == 409  # fmt: skip
    assert a.state() == a_state
    for path in ["state", "consent", "advance", "answers", "ratings"]:
        method = "get" if path == "state" else "post"
        bogus = {"Authorization": "Bearer not-a-token"}
        response = getattr(env.client(), method)(f"/api/v1/participant/{path}", headers=bogus)
        assert response.status_code == 401, path


def test_cookies_are_httponly_samesite_and_secure_behind_https(env) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    def cookies_of(client, **headers: str) -> dict[str, str]:  # noqa: ANN001
        join = client.post(
            f"/api/v1/studies/{SLUG}/participants", json={"params": {}}, headers=headers
        )
        login = admin_login(client, **headers)
        return {
            "participant": join.headers["set-cookie"],
            "admin": login.headers["set-cookie"],
            "login_form": client.get("/admin/login", headers=headers).headers["set-cookie"],
        }

    for name, cookie in cookies_of(env.client()).items():
        assert "httponly" in cookie.lower() and "samesite=" in cookie.lower(), name
        assert "secure" not in cookie.lower().replace("samesite", ""), name
    proto = {"X-Forwarded-Proto": "https"}
    untrusted = cookies_of(env.client(), **proto)
    assert not any("; secure" in c.lower() for c in untrusted.values())
    with TestClient(app_of(env, forwarded_allow_ips="testclient")) as proxied:
        for name, cookie in cookies_of(proxied, **proto).items():
            assert "; secure" in cookie.lower(), name
    with TestClient(env.app, base_url="https://testserver") as https:
        assert all("; secure" in c.lower() for c in cookies_of(https).values())


# --- login rate limit ----------------------------------------------------------------------


def test_login_failures_are_rate_limited_per_client(env) -> None:  # noqa: ANN001
    client = env.client()
    for _ in range(5):
        assert admin_login(client, "wrong").status_code == 401
    limited = admin_login(client, "wrong")
    assert limited.status_code == 429
    assert 1 <= int(limited.headers["retry-after"]) <= 301
    assert "Too many failed logins" in limited.text
    assert admin_login(client).status_code == 429  # even the right token, until it expires
    assert env.app.state.login_limiter.retry_after("other-host") is None


def test_wrong_bearer_tokens_share_the_login_limit(env) -> None:  # noqa: ANN001
    """Issue 11 item 6: one limiter for every admin credential check (form and Bearer)."""
    client = env.client()
    wrong = {"Authorization": "Bearer not-the-token"}
    for _ in range(5):
        assert client.get("/api/v1/admin/studies", headers=wrong).status_code == 403
    limited = client.get("/api/v1/admin/studies", headers=wrong)
    assert limited.status_code == 429 and int(limited.headers["retry-after"]) >= 1
    assert client.get("/api/v1/admin/studies", headers=ADMIN).status_code == 429
    assert admin_login(client).status_code == 429  # the login form is locked out as well
    env.app.state.login_limiter.succeeded("testclient")
    for _ in range(5):
        assert admin_login(client, "wrong").status_code == 401
    # during a lock-out of the login form, Bearer guesses are refused too
    assert client.get("/api/v1/admin/studies", headers=wrong).status_code == 429


def test_cookie_authenticated_admin_writes_need_the_same_origin(env) -> None:  # noqa: ANN001
    """Issue 11 item 3: CSRF through the admin cookie on the JSON API."""
    client = env.client()
    person = Participant(env.client())
    assert admin_login(client).status_code == 303
    evil = {"Origin": "http://evil.example"}
    form = {"content-type": "application/x-www-form-urlencoded"}
    for action in ("pause", "open", "close"):
        url = f"/api/v1/admin/studies/{SLUG}/{action}"
        refused = client.post(url, content=b"x=1", headers={**evil, **form})
        assert refused.status_code == 403, refused.text
        cross = client.post(url, headers={"Sec-Fetch-Site": "cross-site", **evil})
        assert cross.status_code == 403
        assert client.post(url).status_code == 403  # no proof of origin at all
    gone = client.delete(f"/api/v1/admin/participants/{person.id}", headers=evil)
    assert gone.status_code == 403
    assert client.get(f"/api/v1/admin/studies/{SLUG}").json()["status"] == "open"
    assert person.get().status_code == 200
    # from a page of this site: Sec-Fetch-Site, a matching Origin, or the session's CSRF token
    same = client.post(
        f"/api/v1/admin/studies/{SLUG}/pause", headers={"Sec-Fetch-Site": "same-origin"}
    )
    assert same.status_code == 200, same.text
    origin = {"Origin": "http://testserver"}
    assert client.post(f"/api/v1/admin/studies/{SLUG}/open", headers=origin).status_code == 200
    page = client.get(f"/admin/studies/{SLUG}").text
    token = page.split('name="csrf_token" value="', 1)[1].split('"', 1)[0]
    url = f"/api/v1/admin/participants/{person.id}"
    assert client.delete(url, headers={"X-CSRF-Token": token}).status_code == 200
    # reads through the cookie and every Bearer request are unchanged
    assert client.get("/api/v1/admin/studies", headers=evil).status_code == 200
    bearer = env.client().post(f"/api/v1/admin/studies/{SLUG}/close", headers={**ADMIN, **evil})
    assert bearer.status_code == 200


def test_login_limiter_window_slides_and_success_resets() -> None:
    now = [1000.0]
    limiter = security.LoginLimiter(max_failures=2, window_s=300, clock=lambda: now[0])
    limiter.failed("a")
    limiter.failed("a")
    assert limiter.retry_after("a") == 301
    now[0] += 200
    assert limiter.retry_after("a") == 101
    now[0] += 100.5
    assert limiter.retry_after("a") is None
    limiter.failed("b")
    limiter.succeeded("b")
    limiter.failed("b")
    assert limiter.retry_after("b") is None


# --- escaping ------------------------------------------------------------------------------


@pytest.mark.parametrize("markup", XSS)
def test_hostile_strings_are_rendered_escaped(env, markup) -> None:  # noqa: ANN001
    client = env.client()
    patch = {"name": markup, "config": {"consent_text": markup, "consent_title": markup}}
    assert (
        client.patch(f"/api/v1/admin/studies/{SLUG}", json=patch, headers=ADMIN).status_code == 200
    )
    p = Participant(client, markup, PROLIFIC_PID=markup, STUDY_ID=markup)
    step = p.state()["step"]
    assert step["text"] == markup and step["title"] == markup  # JSON: the JS sets textContent
    p.to_learning()
    p.answer_current()
    assert admin_login(client).status_code == 303
    pages = ["/", f"/s/{SLUG}", "/admin", f"/admin/studies/{SLUG}", f"/admin/participants/{p.id}"]
    pages += [f"/admin/studies/{SLUG}/edit"]
    for path in pages:
        response = client.get(path, params={"PROLIFIC_PID": markup})
        assert response.status_code == 200, path
        assert "text/html" in response.headers["content-type"]
        assert markup not in response.text, path
        assert "<script>alert" not in response.text and "<img src=x" not in response.text
    shown = client.get(f"/admin/participants/{p.id}").text
    assert "&lt;" in shown and ("alert(1)" in shown)  # there, but as text
    export = client.get(f"/api/v1/admin/studies/{SLUG}/export/participants.csv", headers=ADMIN)
    assert export.headers["content-type"].startswith("text/csv")
    assert export.headers["x-content-type-options"] == "nosniff"
    rows = list(csv.DictReader(io.StringIO(export.text)))
    assert rows[0]["PROLIFIC_PID"] == markup and rows[0]["external_id"] == markup


def test_the_js_renders_server_text_with_text_content() -> None:
    for script in sorted((ROOT / "static" / "js").glob("*.js")):
        text = script.read_text()
        for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval("):
            assert sink not in text, f"{script.name} uses {sink}"


# --- database locked or unavailable --------------------------------------------------------


def short_busy_app(env):  # noqa: ANN001, ANN201
    """An app on ``env``'s database whose SQLite connections wait only 50 ms for a lock."""
    app = create_app(env.app.state.settings)
    engine = make_engine(env.url)

    @event.listens_for(engine, "connect")
    def _short_wait(dbapi_connection, _record) -> None:  # noqa: ANN001
        dbapi_connection.execute("PRAGMA busy_timeout=50")

    app.state.engine, app.state.sessions = engine, make_sessionmaker(engine)
    return app


def test_a_locked_database_is_a_clear_503_and_nothing_is_written(env) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    if not env.url.startswith("sqlite"):
        pytest.skip("holds a SQLite file lock")
    p = Participant(env.client(), "locked")
    p.to_learning()
    before = env.counts()
    with TestClient(short_busy_app(env)) as client:
        holder = sqlite3.connect(env.url.split(":///", 1)[1], isolation_level=None)
        holder.execute("BEGIN EXCLUSIVE")
        try:
            join = client.post(f"/api/v1/studies/{SLUG}/participants", json={"params": {}})
            answer = client.post(
                "/api/v1/participant/answers",
                json={"query_index": 0, "subquery": 1, "choice": "A", "rt_ms": 5},
                headers=p.headers,
            )
            page = client.get(f"/s/{SLUG}")
        finally:
            holder.execute("ROLLBACK")
            holder.close()
        for response in (join, answer):
            assert response.status_code == 503
            assert response.json() == {"detail": "The server is busy; please retry"}
            assert response.headers["retry-after"] == "2"
        assert page.status_code == 503 and "text/html" in page.headers["content-type"]
        assert "The server is busy; please retry" in page.text
        assert env.counts() == before
        assert client.get(f"/api/v1/studies/{SLUG}").status_code == 200  # lock gone: fine


@SQLITE_ONLY
def test_a_failure_mid_transaction_leaves_no_partial_rows(env) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    app = short_busy_app(env)

    @event.listens_for(app.state.engine, "before_cursor_execute")
    def _fail_on_token(conn, cursor, statement, *_args) -> None:  # noqa: ANN001
        if statement.startswith("INSERT INTO participant_tokens"):
            raise OperationalError(statement, {}, Exception("disk I/O error"))

    before = env.counts()
    with TestClient(app) as client:
        response = client.post(f"/api/v1/studies/{SLUG}/participants", json={"params": {}})
    assert response.status_code == 503
    assert response.json()["detail"] == "The server is busy; please retry"
    assert env.counts() == before  # the participant row flushed before the token is gone


def test_an_unavailable_database_is_a_503(env, tmp_path) -> None:  # noqa: ANN001
    from fastapi.testclient import TestClient

    gone = tmp_path / "gone"
    gone.mkdir()
    settings = replace(env.app.state.settings, database_url=f"sqlite:///{gone / 'db.sqlite3'}")
    app = create_app(settings)
    gone.rmdir()
    with TestClient(app) as client:
        response = client.get(f"/api/v1/studies/{SLUG}")  # the list is off by default (issue 12)
        assert response.status_code == 503, response.text
        assert response.json() == {  # a storage failure (app.study.storage), not a busy server
            "detail": "The server cannot store data right now (the database file cannot be "
            "opened); please retry"
        }
