"""A participant driving the API through one client, for the API tests."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

SLUG = "test"
ADMIN_TOKEN = "test-admin-token"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def logged_in(env):  # noqa: ANN001, ANN201
    """A client of ``env`` with an admin session (the /admin pages take the cookie, not the
    token)."""
    client = env.client()
    client.get("/admin/login")
    form = {"password": ADMIN_TOKEN, "csrf_token": client.cookies.get("rdyn_admin_login")}
    assert client.post("/admin/login", data=form, follow_redirects=False).status_code == 303
    return client


class Participant:
    """A participant driving the API through one client with a bearer token."""

    def __init__(self, client: TestClient, external_id: str | None = None, **params: str) -> None:
        self.client = client
        body = {"external_id": external_id, "params": params}
        self.join = client.post(f"/api/v1/studies/{SLUG}/participants", json=body)
        assert self.join.status_code in (200, 201), self.join.text
        self.id = self.join.json()["participant_id"]
        self.headers = {"Authorization": f"Bearer {self.join.json()['token']}"}

    def get(self, path: str = "state"):  # noqa: ANN201
        return self.client.get(f"/api/v1/participant/{path}", headers=self.headers)

    def post(self, path: str, body: object):  # noqa: ANN201
        return self.client.post(f"/api/v1/participant/{path}", json=body, headers=self.headers)

    def state(self, timeout: float = 600.0) -> dict:
        """The state, read again (as the page does) while the next step is being prepared."""
        deadline = time.monotonic() + timeout
        while True:
            response = self.get()
            assert response.status_code == 200, response.text
            state = response.json()
            if state["step"]["kind"] != "preparing":
                return state
            assert time.monotonic() < deadline, "the next step was never ready"
            time.sleep(0.02)

    def ok(self, path: str, body: object) -> dict:
        response = self.post(path, body)
        assert response.status_code == 200, response.text
        return response.json()

    def to_learning(self) -> dict:
        self.ok("consent", {"agree": True})
        self.ok("advance", {})
        return self.ok("advance", {"choice": "A", "rt_ms": 900})

    def answer_current(self, choice: str = "A") -> dict:
        step = self.state()["step"]
        assert step["kind"] == "subquery", step
        body = {
            "query_index": step["query_index"],
            "subquery": step["subquery"],
            "choice": choice,
            "rt_ms": 1500,
            "replays": 1,
            "events": [{"type": "play", "t": 0}, {"type": "ended", "t": 5000}],
        }
        return self.ok("answers", body)

    def rate_current(self, value: int = 4) -> dict:
        step = self.state()["step"]
        assert step["kind"] == "rating", step
        ratings = {clip["id"]: value for clip in step["clips"]}
        return self.ok(
            "ratings", {"item_index": step["item_index"], "ratings": ratings, "rt_ms": 8000}
        )
