"""Admin authentication: token, session cookie, CSRF, page redirect, token file."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi import Depends, FastAPI, Request, Response
from fastapi.testclient import TestClient

from app.web import auth
from app.web.settings import Settings
from tests.web.helpers import ADMIN, ADMIN_TOKEN, Participant


def _settings(**kw: object) -> Settings:
    return Settings(environment="test", secret_key="s3cret", admin_token=ADMIN_TOKEN, **kw)


@pytest.fixture
def mini() -> TestClient:
    """A tiny app exposing the auth helpers."""
    app = FastAPI()
    app.state.settings = _settings()

    @app.post("/login")
    def login(request: Request, response: Response) -> dict:
        auth.login_session(response, request.app.state.settings, request=request)
        return {}

    @app.get("/csrf")
    def csrf(request: Request) -> dict:
        return {"token": auth.csrf_token(request)}

    @app.post("/form")
    def form(request: Request, token: str = "") -> dict:
        auth.verify_csrf(request, token)
        return {"ok": True}

    @app.get("/api", dependencies=[Depends(auth.require_admin)])
    def api() -> dict:
        return {"ok": True}

    @app.get("/page", dependencies=[Depends(auth.require_admin_page)])
    def page() -> dict:
        return {"ok": True}

    @app.post("/logout")
    def logout(response: Response) -> dict:
        auth.logout_session(response)
        return {}

    return TestClient(app)


def test_password_is_the_admin_token() -> None:
    settings = _settings()
    assert auth.check_login_password(settings, ADMIN_TOKEN)
    assert not auth.check_login_password(settings, ADMIN_TOKEN + "x")
    assert not auth.check_login_password(settings, "")
    assert not auth.check_login_password(_settings().__class__(admin_token=""), "")


def test_bearer_and_session(mini: TestClient) -> None:
    assert mini.get("/api").status_code == 401
    assert mini.get("/api", headers={"Authorization": "Bearer nope"}).status_code == 403
    assert mini.get("/api", headers=ADMIN).status_code == 200
    page = mini.get("/page?x=1", follow_redirects=False)
    assert page.status_code == 303
    assert page.headers["location"] == "/admin/login?next=%2Fpage%3Fx%3D1"
    assert mini.get("/csrf").json()["token"] == ""
    login = mini.post("/login")
    cookie = login.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "max-age=43200" in cookie
    assert mini.get("/api").status_code == 200
    assert mini.get("/page", follow_redirects=False).status_code == 200
    token = mini.get("/csrf").json()["token"]
    assert len(token) == 64
    assert mini.post("/form", params={"token": token}).status_code == 200
    assert (
        mini.post(
            "/form", params={"token": token[:-1] + ("1" if token.endswith("0") else "0")}
        ).status_code
        == 403
    )
    assert mini.post("/form").status_code == 403
    mini.post("/logout")
    assert mini.get("/api").status_code == 401


def test_forged_or_stale_cookie_is_refused(mini: TestClient) -> None:
    mini.cookies.set(auth.SESSION_COOKIE, "forged.value.sig")
    assert mini.get("/api").status_code == 401
    mini.post("/login")
    mini.app.state.settings = _settings().__class__(
        environment="test", secret_key="s3cret", admin_token="rotated"
    )
    assert mini.get("/api").status_code == 401  # a new admin token ends old sessions


def test_token_file_generated_once(tmp_path: Path) -> None:
    settings = Settings(admin_token_file=str(tmp_path / "d" / "admin_token"))
    first = auth.ensure_admin_token(settings)
    assert len(first) > 30 and auth.ensure_admin_token(settings) == first
    assert auth.ensure_admin_token(_settings()) == ADMIN_TOKEN


def test_participant_token_is_refused(env) -> None:  # noqa: ANN001
    participant = Participant(env.client())
    response = env.client().get("/api/v1/admin/studies", headers=participant.headers)
    assert response.status_code == 403
