"""Issue 11 in real Chromium: a paused study keeps its participants and tells newcomers to come
back, a closed one asks everyone to return it (item 4); a reload of a rating item keeps the
ratings and "watched" marks (item 8); the wait for a rating item says what is happening
(item 9); dashboard times say UTC (item 11). A server of its own (admin token set)."""

from __future__ import annotations

import re

import httpx
import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import STEP_TIMEOUT_MS, WATCHED, Participant
from tests.browser.researcher import admin_call, log_in
from tests.web.helpers import Participant as ApiParticipant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine
ADMIN_TOKEN = "browser-issue11-admin-token"

# Counts clips starting to play (clip.js adds "is-playing" to a player when it starts).
COUNT_PLAYS_JS = """
window.__clipPlays = 0;
new MutationObserver((changes) => {
  for (const c of changes) {
    if (c.target.classList && c.target.classList.contains("is-playing")
        && !(c.oldValue || "").split(" ").includes("is-playing")) window.__clipPlays += 1;
  }
}).observe(document, {subtree: true, attributes: true, attributeFilter: ["class"],
                      attributeOldValue: true});
"""


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    """A server of its own with RDYN_ADMIN_TOKEN set; yields (url, query db path)."""
    with harness.admin_study_server(
        tmp_path_factory.mktemp("issue11-server"), ADMIN_TOKEN
    ) as served:
        yield served


def test_a_paused_study_keeps_its_participants_and_a_closed_one_asks_to_return_it(
    new_page, server, artifacts
):
    url, query_db = server
    slug = "pw-pause"
    config = {"query_db": str(query_db), "n_queries": 1, "n_ratings": 0, "samples": 200}
    admin_call(
        url,
        ADMIN_TOKEN,
        "POST",
        "/studies",
        {"slug": slug, "name": "Pause study", "config": config},
    )
    admin_call(url, ADMIN_TOKEN, "POST", f"/studies/{slug}/open")
    page = new_page()
    p = Participant(page, url)
    link = f"{url}/s/{slug}?PROLIFIC_PID={p.pid}"
    page.goto(link)
    p.agree()
    expect(page.get_by_role("button", name="Start the practice question")).to_be_visible()
    admin_call(url, ADMIN_TOKEN, "POST", f"/studies/{slug}/pause")

    page.reload()  # already in: goes on where they were
    expect(page.get_by_role("button", name="Start the practice question")).to_be_visible()
    p.read_instructions()
    assert p.wait_for_choice("practice")["kind"] == "practice"
    elsewhere = new_page()  # the same link in another browser: resumed by the recruiter id
    elsewhere.goto(link)
    expect(elsewhere.locator("section.query[data-step-kind=practice]")).to_be_visible(
        timeout=STEP_TIMEOUT_MS
    )

    newcomer = new_page()
    newcomer.goto(f"{url}/s/{slug}?PROLIFIC_PID=someone-new")  # the JS is refused the join
    panel = newcomer.locator(".study-unavailable[data-status=paused]")
    expect(panel).to_contain_text("This study is paused")
    expect(panel).to_contain_text("come back later")
    newcomer.screenshot(path=artifacts / "study-paused.png")
    bare = new_page()
    bare.goto(f"{url}/s/{slug}")  # no id, no cookie: the server's page says the same
    expect(bare.locator(".study-unavailable[data-status=paused]")).to_contain_text("paused")
    for shown in (page, newcomer, bare):
        expect(shown.get_by_text("Page not found")).to_have_count(0)

    admin_call(url, ADMIN_TOKEN, "POST", f"/studies/{slug}/close")
    for shown in (page, newcomer):
        shown.reload()
        closed = shown.locator(".study-unavailable[data-status=closed]")
        expect(closed).to_contain_text("This study has closed")
        expect(closed).to_contain_text("return it")
    page.screenshot(path=artifacts / "study-closed.png")
    assert p.errors == []


def test_reloading_a_rating_item_keeps_the_ratings_and_watched_marks(new_page, server, artifacts):
    url, _ = server
    page = new_page()
    p = Participant(page, url)
    p.open()
    p.to_learning()
    for label in ("A", "B", "A", "B"):
        p.choose(label)
    page.wait_for_selector("section.rating", timeout=STEP_TIMEOUT_MS)
    cards = page.locator(".rating-card")
    n = cards.count()
    for i in range(n):
        expect(cards.nth(i)).to_have_class(WATCHED, timeout=20_000)
    for i in range(n - 1):  # every car but the last rated, then the page is reloaded
        cards.nth(i).locator(f"label[for=rating-{i}-{i % 7 + 1}]").click()
    page.add_init_script(COUNT_PLAYS_JS)  # from the reload on: count clips starting to play
    page.reload()
    page.wait_for_selector("section.rating", timeout=STEP_TIMEOUT_MS)
    cards = page.locator(".rating-card")
    for i in range(n):
        expect(cards.nth(i)).to_have_class(WATCHED)
    # Watched without playing anything again (clips run at 20x here, so a replay of all of
    # them would also end within seconds: what is checked is that none started).
    assert page.evaluate("window.__clipPlays") == 0
    cards.nth(0).get_by_role("button", name="Play").click()  # the count sees a replay
    page.wait_for_function("window.__clipPlays >= 1")
    expect(cards.nth(0)).to_have_class(WATCHED)
    for i in range(n - 1):
        expect(cards.nth(i).locator(f"#rating-{i}-{i % 7 + 1}")).to_be_checked()
    expect(page.locator(".query-actions .status")).to_have_text("To continue, rate 1 more car.")
    page.screenshot(path=artifacts / "rating-after-reload.png", full_page=True)
    cards.nth(n - 1).locator(f"label[for=rating-{n - 1}-4]").click()
    p.mark_stale()
    page.get_by_role("button", name="Submit ratings").click()
    assert p.completion_code().strip()
    left = page.evaluate("Object.keys(sessionStorage).filter((k) => k.startsWith('rdyn:rating:'))")
    assert left == []
    assert p.errors == []


def test_the_wait_for_a_rating_item_says_what_is_happening(new_page, server, artifacts):
    """The page shows the server's message for the step ``preparing`` and how long it has
    waited (the planner's wait can be long on a busy server; here it is held by the test)."""
    url, _ = server
    page = new_page()
    p = Participant(page, url)
    p.open()
    p.to_learning()
    for label in ("A", "B", "A"):
        p.choose(label)
    held = {"left": 6}
    message = "Computing the clips of rating 1 from your answers"

    def preparing(route):
        held["left"] -= 1
        state = route.fetch().json()
        if held["left"] >= 0 and state["phase"] == "rating":
            state["step"] = {
                "kind": "preparing",
                "what": "rating",
                "item_index": 0,
                "message": f"{message}: held by the test.",
            }
        route.fulfill(json=state)

    page.route(re.compile(r"/participant/(state|answers)$"), preparing)
    p.choose("B")
    box = page.locator("[data-step-kind=preparing]")
    expect(box).to_contain_text(message)
    expect(box.locator(".preparing-elapsed")).to_contain_text("Working on it for", timeout=30_000)
    page.screenshot(path=artifacts / "preparing-message.png")
    page.wait_for_selector("section.rating", timeout=STEP_TIMEOUT_MS)
    assert p.errors == []


def test_dashboard_times_say_utc(new_page, server):
    url, _ = server
    with httpx.Client(base_url=url, timeout=60) as client:
        ApiParticipant(client)
    page = new_page()
    log_in(page, url, ADMIN_TOKEN, then=f"/admin/studies/{harness.STUDY}")
    started = page.locator("table time").first
    expect(started).to_have_text(re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d UTC$"))
    expect(page.locator("#refresh-note")).to_contain_text("UTC", timeout=15_000)
