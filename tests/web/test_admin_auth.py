"""Admin authentication (``app.web.auth``): token, session cookie, CSRF, page redirect, token
file, on a small app with the real middlewares, and on the real app.

Session cookies that are expired, signed with another key or salt, or hold the wrong payload
are no session; the CSRF token belongs to one session and one secret; a cookie-authenticated
write needs proof that it comes from this site; wrong Bearer tokens are rate limited together
with the login form; the token file is made once, private, and re-made when empty.
"""

from __future__ import annotations

import stat
import time
from pathlib import Path

import pytest
from fastapi import Depends, FastAPI, Request, Response
from fastapi.testclient import TestClient
from itsdangerous import TimestampSigner, URLSafeTimedSerializer

from app.web import auth, security
from app.web.settings import Settings
from tests.web.helpers import ADMIN, ADMIN_TOKEN, Participant

SECRET = "a-test-secret-key"


def _settings(**changes: object) -> Settings:
    values = dict(environment="test", secret_key=SECRET, admin_token=ADMIN_TOKEN)
    return Settings(**{**values, **changes})


def make_app(settings: Settings | None = None, *, limiter: bool = True) -> FastAPI:
    """An app with the auth dependencies on a few routes and, by default, the security
    middlewares and login limiter of the real app (``security.install``)."""
    settings = settings or _settings()
    app = FastAPI()
    app.state.settings = settings
    if limiter:
        security.install(app, settings)

    @app.post("/login")
    def login(request: Request, response: Response) -> dict:
        return {"sid": auth.login_session(response, request.app.state.settings, request=request)}

    @app.post("/logout")
    def logout(response: Response) -> dict:
        auth.logout_session(response)
        return {}

    @app.get("/whoami")
    def whoami(request: Request) -> dict:
        return {
            "admin": auth.is_admin(request),
            "sid": auth.session_id(request),
            "csrf": auth.csrf_token(request),
        }

    @app.get("/api", dependencies=[Depends(auth.require_admin)])
    def read() -> dict:
        return {"ok": True}

    @app.post("/api", dependencies=[Depends(auth.require_admin)])
    def write() -> dict:
        return {"written": True}

    @app.post("/form")
    def form(request: Request, csrf_token: str = "") -> dict:
        auth.verify_csrf(request, csrf_token)
        return {"ok": True}

    @app.get("/page", dependencies=[Depends(auth.require_admin_page)])
    def page() -> dict:
        return {"page": True}

    return app


@pytest.fixture
def client() -> TestClient:
    with TestClient(make_app()) as made:
        yield made


def _cookie(
    payload: object, *, secret: str = SECRET, salt: str = auth.SESSION_SALT, age_s: int = 0
) -> str:
    """A session cookie value as ``login_session`` signs it, made ``age_s`` seconds ago."""

    class Backdated(TimestampSigner):
        def get_timestamp(self) -> int:
            return int(time.time()) - age_s

    return URLSafeTimedSerializer(secret, salt=salt, signer=Backdated).dumps(payload)


def _fingerprint(token: str = ADMIN_TOKEN) -> str:
    return auth._token_fingerprint(_settings(admin_token=token))


# --- the token, the session, the page redirect ------------------------------------------------


def test_password_is_the_admin_token() -> None:
    settings = _settings()
    assert auth.check_login_password(settings, ADMIN_TOKEN)
    assert not auth.check_login_password(settings, ADMIN_TOKEN + "x")
    assert not auth.check_login_password(settings, "")
    assert not auth.check_login_password(Settings(admin_token=""), "")


def test_bearer_and_session(client: TestClient) -> None:
    assert client.get("/api").status_code == 401
    assert client.get("/api", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert client.get("/api", headers=ADMIN).status_code == 200
    page = client.get("/page?x=1", follow_redirects=False)
    assert page.status_code == 303
    assert page.headers["location"] == "/admin/login?next=%2Fpage%3Fx%3D1"
    login = client.post("/login")
    cookie = login.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "max-age=43200" in cookie
    assert client.get("/api").status_code == 200
    assert client.get("/page", follow_redirects=False).status_code == 200
    token = client.get("/whoami").json()["csrf"]
    assert client.post("/form", params={"csrf_token": token}).status_code == 200
    flipped = token[:-1] + ("1" if token.endswith("0") else "0")
    assert client.post("/form", params={"csrf_token": flipped}).status_code == 403
    assert client.post("/form").status_code == 403


def test_a_forged_cookie_is_no_session(client: TestClient) -> None:
    client.cookies.set(auth.SESSION_COOKIE, "forged.value.sig")
    assert client.get("/api").status_code == 401


def test_participant_token_is_refused(env) -> None:  # noqa: ANN001
    participant = Participant(env.client())
    response = env.client().get("/api/v1/admin/studies", headers=participant.headers)
    assert response.status_code == 403


def test_token_file_generated_once(tmp_path: Path) -> None:
    settings = Settings(admin_token_file=str(tmp_path / "d" / "admin_token"))
    first = auth.ensure_admin_token(settings)
    assert len(first) > 30 and auth.ensure_admin_token(settings) == first
    assert auth.ensure_admin_token(_settings()) == ADMIN_TOKEN


# --- the session cookie ----------------------------------------------------------------------


def test_a_login_makes_a_session_that_is_admin_until_logout(client: TestClient) -> None:
    assert client.get("/whoami").json() == {"admin": False, "sid": None, "csrf": ""}
    sid = client.post("/login").json()["sid"]
    me = client.get("/whoami").json()
    assert me["admin"] is True and me["sid"] == sid and len(me["csrf"]) == 64
    assert client.get("/api").json() == {"ok": True}
    logout = client.post("/logout")
    assert auth.SESSION_COOKIE in logout.headers["set-cookie"]
    assert "max-age=0" in logout.headers["set-cookie"].lower()
    assert client.get("/whoami").json()["admin"] is False
    assert client.get("/api").status_code == 401


def test_each_login_is_a_new_session_with_its_own_csrf_token() -> None:
    app = make_app()
    with TestClient(app) as one, TestClient(app) as two:
        one.post("/login")
        two.post("/login")
        a, b = one.get("/whoami").json(), two.get("/whoami").json()
        assert a["sid"] != b["sid"] and a["csrf"] != b["csrf"]
        assert one.post("/form", params={"csrf_token": a["csrf"]}).status_code == 200
        refused = one.post("/form", params={"csrf_token": b["csrf"]})  # another session's
        assert refused.status_code == 403 and "CSRF" in refused.json()["detail"]


def test_the_csrf_token_depends_on_the_secret_key() -> None:
    tokens = []
    for secret in ("first-secret", "second-secret"):
        settings = _settings(secret_key=secret)
        cookie = _cookie({"sid": "fixed-session", "fp": _fingerprint()}, secret=secret)
        with TestClient(make_app(settings)) as c:
            c.cookies.set(auth.SESSION_COOKIE, cookie)
            tokens.append(c.get("/whoami").json()["csrf"])
    assert tokens[0] != tokens[1] and all(len(t) == 64 for t in tokens)  # one session id


def test_a_session_of_almost_twelve_hours_is_valid_and_older_is_not(client: TestClient) -> None:
    payload = {"sid": "s1", "fp": _fingerprint()}
    client.cookies.set(auth.SESSION_COOKIE, _cookie(payload, age_s=auth.SESSION_MAX_AGE - 60))
    assert client.get("/whoami").json()["sid"] == "s1"
    client.cookies.set(auth.SESSION_COOKIE, _cookie(payload, age_s=auth.SESSION_MAX_AGE + 60))
    assert client.get("/whoami").json()["sid"] is None
    assert client.get("/api").status_code == 401
    page = client.get("/page", follow_redirects=False)
    assert page.status_code == 303 and page.headers["location"] == "/admin/login?next=%2Fpage"


@pytest.mark.parametrize(
    "cookie",
    [
        pytest.param(_cookie({"sid": "s", "fp": "x"}, secret="another-secret"), id="other-key"),
        pytest.param(_cookie({"sid": "s", "fp": "x"}, salt="other-salt"), id="other-salt"),
        pytest.param("not-a-signed-value", id="garbage"),
        pytest.param("", id="empty"),
    ],
)
def test_a_cookie_not_signed_for_admin_sessions_is_no_session(
    client: TestClient, cookie: str
) -> None:
    client.cookies.set(auth.SESSION_COOKIE, cookie)
    assert client.get("/whoami").json() == {"admin": False, "sid": None, "csrf": ""}
    assert client.get("/api").status_code == 401


@pytest.mark.parametrize(
    "payload",
    [
        pytest.param(["sid", "fp"], id="a-list"),
        pytest.param("just-a-string", id="a-string"),
        pytest.param({"sid": "s"}, id="no-fingerprint"),
        pytest.param({"sid": 12345, "fp": None}, id="sid-not-text"),
    ],
)
def test_a_validly_signed_cookie_with_a_wrong_payload_is_no_session(
    client: TestClient, payload: object
) -> None:
    if isinstance(payload, dict) and "fp" in payload:
        payload = {**payload, "fp": _fingerprint()}  # right fingerprint, sid not a string
    client.cookies.set(auth.SESSION_COOKIE, _cookie(payload))
    assert client.get("/whoami").json()["sid"] is None
    assert client.get("/api").status_code == 401


def test_a_session_made_under_another_admin_token_is_no_session(client: TestClient) -> None:
    client.cookies.set(auth.SESSION_COOKIE, _cookie({"sid": "s", "fp": _fingerprint("old-token")}))
    assert client.get("/whoami").json()["sid"] is None
    client.cookies.set(auth.SESSION_COOKIE, _cookie({"sid": "s", "fp": _fingerprint()}))
    assert client.get("/whoami").json()["sid"] == "s"


def test_the_session_cookie_is_secure_over_https_or_when_configured() -> None:
    def cookie_of(app: FastAPI, base_url: str) -> str:
        with TestClient(app, base_url=base_url) as c:
            return c.post("/login").headers["set-cookie"].lower()

    plain = cookie_of(make_app(), "http://testserver")
    assert "; secure" not in plain and "httponly" in plain and "samesite=strict" in plain
    assert "; secure" in cookie_of(make_app(), "https://testserver")
    assert "; secure" in cookie_of(make_app(_settings(cookie_secure=True)), "http://testserver")


# --- Bearer tokens ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("header", "admin"),
    [
        (f"Bearer {ADMIN_TOKEN}", True),
        (f"bearer {ADMIN_TOKEN}", True),
        (f"BEARER   {ADMIN_TOKEN}  ", True),
        (f"Bearer {ADMIN_TOKEN}x", False),
        ("Bearer ", False),
        (f"Basic {ADMIN_TOKEN}", False),
        (ADMIN_TOKEN, False),
    ],
)
def test_is_admin_reads_the_bearer_scheme_case_insensitively(
    client: TestClient, header: str, admin: bool
) -> None:
    assert client.get("/whoami", headers={"Authorization": header}).json()["admin"] is admin


def test_a_wrong_bearer_beats_a_valid_session(client: TestClient) -> None:
    client.post("/login")
    wrong = {"Authorization": "Bearer not-it"}
    assert client.get("/whoami", headers=wrong).json()["admin"] is False
    assert client.get("/api", headers=wrong).status_code == 403


def test_no_credentials_is_401_with_a_bearer_challenge(client: TestClient) -> None:
    response = client.get("/api")
    assert response.status_code == 401
    assert response.headers["www-authenticate"] == "Bearer"
    assert "Authorization: Bearer" in response.json()["detail"]


def test_wrong_bearers_are_limited_and_a_right_one_clears_the_count() -> None:
    app = make_app(_settings(login_max_failures=3, login_window_seconds=600))
    wrong = {"Authorization": "Bearer guess"}
    with TestClient(app) as c:
        for _ in range(2):
            assert c.get("/api", headers=wrong).status_code == 403
        assert c.get("/api", headers=ADMIN).status_code == 200  # success forgets the failures
        for _ in range(3):
            assert c.get("/api", headers=wrong).status_code == 403
        limited = c.get("/api", headers=ADMIN)
        assert limited.status_code == 429  # even the right token waits out the window
        assert 1 <= int(limited.headers["retry-after"]) <= 601
        assert "try again in" in limited.json()["detail"]
        assert c.post("/api", headers=ADMIN).status_code == 429


def test_without_a_limiter_a_wrong_bearer_is_still_refused() -> None:
    with TestClient(make_app(limiter=False)) as c:
        assert c.get("/api", headers={"Authorization": "Bearer nope"}).status_code == 403
        assert c.get("/api", headers=ADMIN).status_code == 200


def test_an_empty_admin_token_lets_no_one_in() -> None:
    settings = _settings(admin_token="")
    assert not auth.check_login_password(settings, "")
    assert not auth.check_login_password(settings, None)  # type: ignore[arg-type]
    with TestClient(make_app(settings)) as c:
        assert c.get("/api", headers={"Authorization": "Bearer "}).status_code == 403


# --- cookie-authenticated writes: proof of origin --------------------------------------------


@pytest.mark.parametrize(
    ("headers", "allowed"),
    [
        ({}, False),
        ({"Sec-Fetch-Site": "same-origin"}, True),
        ({"Sec-Fetch-Site": "same-site"}, False),
        ({"Sec-Fetch-Site": "cross-site", "Origin": "http://testserver"}, False),
        ({"Sec-Fetch-Site": "none"}, False),
        ({"Origin": "http://testserver"}, True),
        ({"Origin": "HTTP://TESTSERVER"}, True),
        ({"Origin": "https://testserver"}, False),
        ({"Origin": "http://testserver.evil.example"}, False),
        ({"Origin": "null"}, False),
        ({"Referer": "http://testserver/admin"}, False),
    ],
)
def test_a_cookie_write_needs_the_same_origin(
    client: TestClient, headers: dict, allowed: bool
) -> None:
    client.post("/login")
    response = client.post("/api", headers=headers)
    assert response.status_code == (200 if allowed else 403), response.text
    if not allowed:
        assert "cross-site request refused" in response.json()["detail"]
    assert client.get("/api", headers=headers).status_code == 200  # reads need no proof


def test_a_cookie_write_with_the_sessions_csrf_header_is_allowed_from_anywhere(
    client: TestClient,
) -> None:
    client.post("/login")
    token = client.get("/whoami").json()["csrf"]
    evil = {"Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}
    assert client.post("/api", headers={**evil, auth.CSRF_HEADER: token}).status_code == 200
    forged = token[:-1] + ("0" if token[-1] != "0" else "1")
    assert client.post("/api", headers={**evil, auth.CSRF_HEADER: forged}).status_code == 403
    assert client.post("/api", headers={**evil, auth.CSRF_HEADER: ""}).status_code == 403


def test_a_bearer_write_needs_no_proof_of_origin(client: TestClient) -> None:
    evil = {"Origin": "http://evil.example", "Sec-Fetch-Site": "cross-site"}
    assert client.post("/api", headers={**ADMIN, **evil}).json() == {"written": True}


def test_the_csrf_form_check_needs_a_session() -> None:
    with TestClient(make_app()) as c:
        refused = c.post("/form", params={"csrf_token": "0" * 64})
        assert refused.status_code == 403 and "reload the page" in refused.json()["detail"]


def test_the_login_redirect_keeps_the_query_string(client: TestClient) -> None:
    page = client.get("/page?study=a b&tab=2", follow_redirects=False)
    assert page.status_code == 303
    assert page.headers["location"] == "/admin/login?next=%2Fpage%3Fstudy%3Da%2520b%26tab%3D2"
    client.post("/login")
    assert client.get("/page").json() == {"page": True}


# --- the admin token file --------------------------------------------------------------------


def test_the_token_file_is_private_and_read_back_stripped(tmp_path: Path) -> None:
    path = tmp_path / "secrets" / "admin_token"
    settings = Settings(admin_token_file=str(path))
    token = auth.ensure_admin_token(settings)
    assert path.read_text() == token + "\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    path.write_text("  chosen-by-hand  \n")
    assert auth.ensure_admin_token(settings) == "chosen-by-hand"


def test_an_empty_token_file_gets_a_new_token(tmp_path: Path) -> None:
    path = tmp_path / "admin_token"
    path.write_text("\n")
    token = auth.ensure_admin_token(Settings(admin_token_file=str(path)))
    assert len(token) >= 40 and path.read_text().strip() == token
    other = auth.ensure_admin_token(Settings(admin_token_file=str(tmp_path / "other")))
    assert other != token  # drawn, not derived


def test_the_configured_token_wins_and_no_file_is_written(tmp_path: Path) -> None:
    path = tmp_path / "admin_token"
    assert auth.ensure_admin_token(_settings(admin_token_file=str(path))) == ADMIN_TOKEN
    assert not path.exists()
