"""The API tests' helpers: a participant on the one participant-API client, the dashboard
login, a dry run of the test study."""

from __future__ import annotations

import numpy as np

from app.web.dryrun.client import ParticipantApi
from app.web.dryrun.report import DryRunReport
from app.web.dryrun.simulate import run_dry_run

SLUG = "test"
ADMIN_TOKEN = "test-admin-token"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def admin_login(client, password: str = ADMIN_TOKEN, **headers: str):  # noqa: ANN001, ANN201
    """Post the dashboard login form (with its double-submit CSRF token); the response."""
    client.get("/admin/login")
    token = client.cookies.get("rdyn_admin_login")
    form = {"password": password, "csrf_token": token, "next": "/admin"}
    return client.post("/admin/login", data=form, headers=headers, follow_redirects=False)


def logged_in(env):  # noqa: ANN001, ANN201
    """A client of ``env`` with an admin session (the /admin pages take the cookie, not the
    token)."""
    client = env.client()
    assert admin_login(client).status_code == 303
    return client


def dry_run(env, *, n: int = 1, seed: int = 0, **options: object) -> DryRunReport:  # noqa: ANN001
    """A dry run of ``n`` simulated participants (oracle users unless ``user=``) of the test
    study through a new client of ``env``."""
    options = {"user": "oracle", "rng": np.random.default_rng(seed), **options}
    return run_dry_run(env.client(), slug=SLUG, admin_token=ADMIN_TOKEN, n=n, **options)


def answer_body(step: dict, choice: str = "A") -> dict:
    """The body of an answer to the sub-query ``step`` (1.2 s, no events)."""
    return {
        "query_index": step["query_index"],
        "subquery": step["subquery"],
        "choice": choice,
        "rt_ms": 1200,
    }


def answering(
    env, external_id: str | None, choices: str = "", rating: int | None = None, **params: str
):  # noqa: ANN001, ANN201, E501
    """A participant of ``env``'s test study who consented, passed the practice and answered
    ``choices`` (a letter per sub-query), then rated the first item ``rating`` (if given)."""
    participant = Participant(env.client(), external_id, **params)
    participant.to_learning()
    for choice in choices:
        participant.answer_current(choice)
    if rating is not None:
        participant.rate_current(rating)
    return participant


class Participant(ParticipantApi):
    """A participant of the test study driving the API through one client with a bearer
    token; the helpers assert that each step succeeds."""

    def __init__(self, client, external_id: str | None = None, **params: str) -> None:  # noqa: ANN001
        super().__init__(client, SLUG, external_id, params)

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
