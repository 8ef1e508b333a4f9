"""Issue 27, item 11: a draft study offers and allows only what a draft can do (open), not
pause or close; the study service refuses any other transition saying what is allowed."""

from __future__ import annotations

import re

import pytest

from app.study.research import admin
from tests.web.helpers import ADMIN
from tests.web.test_preview_pilot import draft, logged_in

TRANSITIONS = [  # (status, what it may do next)
    ("draft", ["open"]),
    ("open", ["pause", "close"]),
    ("paused", ["open", "close"]),
    ("closed", []),
]


@pytest.mark.parametrize(("status", "allowed"), TRANSITIONS)
def test_the_allowed_actions_of_each_status(status, allowed) -> None:  # noqa: ANN001
    assert admin.allowed_actions(status) == allowed


def _status(env, slug: str) -> str:  # noqa: ANN001
    return env.client().get(f"/api/v1/admin/studies/{slug}", headers=ADMIN).json()["status"]


def test_a_draft_cannot_be_paused_or_closed_and_stays_a_draft(env) -> None:  # noqa: ANN001
    draft(env)
    for action in ("pause", "close"):
        refused = env.client().post(f"/api/v1/admin/studies/draft/{action}", headers=ADMIN)
        assert refused.status_code == 409, refused.text
        detail = refused.json()["detail"]
        assert detail == f"cannot {action} a study that is draft: it can only be opened"
        assert _status(env, "draft") == "draft"
    assert env.client().post("/api/v1/admin/studies/draft/open", headers=ADMIN).status_code == 200


def test_a_closed_study_says_it_stays_closed(env) -> None:  # noqa: ANN001
    draft(env)
    client = env.client()
    for action in ("open", "close"):
        assert (
            client.post(f"/api/v1/admin/studies/draft/{action}", headers=ADMIN).status_code == 200
        )
    for action in ("open", "pause"):
        refused = client.post(f"/api/v1/admin/studies/draft/{action}", headers=ADMIN)
        assert refused.status_code == 409
        assert refused.json()["detail"].endswith("it stays closed")
    assert _status(env, "draft") == "closed"


def _buttons(html: str) -> list[str]:
    head = html.split('<div class="button-row">', 1)[1].split("</div>", 1)[0]
    return re.findall(r'name="action" value="([a-z]+)"', head)


def test_the_study_page_shows_only_the_allowed_actions(env) -> None:  # noqa: ANN001
    draft(env)
    browser = logged_in(env)
    for action, status in ((None, "draft"), ("open", "open"), ("pause", "paused")):
        if action:
            assert (
                env.client().post(f"/api/v1/admin/studies/draft/{action}", headers=ADMIN).is_success
            )
        page = browser.get("/admin/studies/draft")
        assert _buttons(page.text) == admin.allowed_actions(status), status
        twin = browser.get("/admin/studies/draft.json").json()
        assert twin["actions"] == admin.allowed_actions(status)
    form = {
        "action": "close",
        "csrf_token": re.search(r'name="csrf_token" value="([^"]+)"', page.text).group(1),
    }
    assert (
        browser.post("/admin/studies/draft/status", data=form, follow_redirects=False).status_code
        == 303
    )
    assert _buttons(browser.get("/admin/studies/draft").text) == []
