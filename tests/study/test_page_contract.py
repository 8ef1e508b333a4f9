"""Every admin page has a ``.json`` twin with the page's context keys (CONVENTIONS 6): the
twin is the read model the page renders, and a key added to one is in the other."""

from __future__ import annotations

import pytest

from app.web import dryrun
from app.web.admin import pages
from tests.web.helpers import SLUG, dry_run, logged_in

# What only the rendered page adds to the read model: its SVG figures, the clip speed of its
# players and the CSRF token of its forms.
PAGE_ONLY = {"figures", "clip_speed", "csrf_token", "csrf_field"}


@pytest.fixture
def admin_client(make_env, monkeypatch):  # noqa: ANN001, ANN201
    """A logged-in dashboard client on a study after a one-participant dry run; the contexts
    the pages render are recorded in ``client.rendered``."""
    env = make_env(n_queries=1, n_ratings=1)
    dry_run(env)
    client = logged_in(env)
    client.rendered = []
    real = pages.render

    def render(request, template, context, status=200):  # noqa: ANN001, ANN202
        client.rendered.append((template, context))
        return real(request, template, context, status)

    monkeypatch.setattr(pages, "render", render)
    return client


def participant_id(client) -> str:  # noqa: ANN001
    board = client.get(f"/admin/studies/{SLUG}.json").json()
    return board["simulated"]["participants"][0]["id"]


@pytest.mark.parametrize(
    "page",
    ["/admin", f"/admin/studies/{SLUG}", f"/admin/studies/{SLUG}/analysis", "participant"],
)
def test_each_admin_page_and_its_json_twin_have_the_same_keys(admin_client, page):
    if page == "participant":
        page = f"/admin/participants/{participant_id(admin_client)}"
    html = admin_client.get(page)
    assert html.status_code == 200, html.text
    (template, context), *_ = admin_client.rendered[-1:]
    twin = admin_client.get(f"{page}.json")
    assert twin.status_code == 200, twin.text
    assert set(twin.json()) == set(context) - PAGE_ONLY, template


def test_the_dry_run_form_has_the_api_bounds(admin_client):
    low, high = dryrun.DRY_RUN_SIZE
    html = admin_client.get(f"/admin/studies/{SLUG}").text
    assert f'name="n" type="number" min="{low}" max="{high}"' in html
