"""Participants take the study in real Chromium against the real server (issue 4).

Each test is a new participant (fresh browser context, own Prolific id). Clips play at 20×
speed (RDYN_CLIP_SPEED) except where a test slows its page down to watch the lock.
"""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine

PLAYERS_JS = """() => ({
  context: document.querySelector(".context-card .clip-player").classList.contains("has-ended"),
  options: [...document.querySelectorAll(".option-card")].map((c) => ({
    ended: c.querySelector(".clip-player").classList.contains("has-ended"),
    seconds: c.querySelector(".clip-seconds").textContent,
    disabled: c.querySelector("button[data-action=choose]").disabled,
  })),
})"""


def through_practice(p: Participant, *, tap: bool = False) -> None:
    """Open the link, consent, read the instructions and answer the practice question."""
    p.open()
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A", tap=tap)


def at_first_subquery(new_page, base_url: str):  # noqa: ANN001, ANN201
    """A new participant's page on query 1.1, through the practice: (page, participant, step)."""
    page = new_page()
    p = Participant(page, base_url)
    through_practice(p)
    return page, p, p.wait_for_choice("subquery")


def test_participant_completes_the_study_by_clicking(new_page, base_url, artifacts):
    page = new_page()
    p = Participant(page, base_url)
    p.open()
    expect(page.get_by_role("button", name="I agree")).to_be_visible()
    p.agree()
    expect(page.get_by_role("heading", name="Instructions")).to_be_visible()
    p.read_instructions()
    practice = p.wait_for_choice("practice")
    assert practice["query_index"] is None
    p.choose("B")

    answered = []
    for query_index, subquery in [(0, 1), (0, 2), (1, 1), (1, 2)]:
        step = p.wait_for_choice("subquery")
        assert (step["query_index"], step["subquery"]) == (query_index, subquery)
        progress = f"Query {query_index + 1} of 2 · part {subquery}"
        expect(page.locator(".study-progress-text")).to_have_text(progress)
        assert {o["side"] for o in step["options"]} == {"left", "right"}
        assert {o["option"] for o in step["options"]} == {"A", "B"}
        if subquery == 2:
            # The context of sub-query 2 is the clip chosen in sub-query 1.
            assert step["context"] and step["context"] == answered[-1]["chosen"]["clip"]
        if (query_index, subquery) == (0, 1):
            page.screenshot(path=artifacts / "subquery-laptop.png")
        answered.append(p.choose("A" if subquery == 1 else "B"))

    p.rate_all(value=6, screenshot=artifacts / "rating-laptop.png")
    assert p.completion_code().strip()
    page.screenshot(path=artifacts / "done-laptop.png")
    assert p.errors == []


def test_choice_stays_locked_until_both_options_have_ended(new_page, base_url, artifacts):
    page = new_page()
    p = Participant(page, base_url)
    through_practice(p)
    p.wait_for_choice("subquery")

    # Reload the same sub-query with clips at 2× (2.5 s each) so the locked phase can be seen.
    def slow_clips(route):
        response = route.fetch()
        body = re.sub(r'data-clip-speed="[^"]*"', 'data-clip-speed="2"', response.text())
        route.fulfill(response=response, body=body)

    page.route(re.compile(rf"/s/{harness.STUDY}(\?|$)"), slow_clips)
    posted = []
    page.on(
        "request",
        lambda r: posted.append(r) if r.method == "POST" and "/answers" in r.url else None,
    )
    page.reload()
    page.wait_for_selector("section.query[data-step-kind=subquery]")

    state = page.evaluate(PLAYERS_JS)
    assert not state["context"] and all(o["disabled"] for o in state["options"])
    # Clicking a locked button or a clip card does nothing.
    p.choose_button("A").click(force=True)
    page.locator(".option-card .clip-svg").first.click()
    page.screenshot(path=artifacts / "subquery-locked.png")

    page.wait_for_selector(".context-card .clip-player.has-ended", timeout=30_000)
    page.wait_for_selector(".options.is-active", timeout=30_000)
    state = page.evaluate(PLAYERS_JS)
    assert not all(o["ended"] for o in state["options"]), state
    assert all(o["disabled"] for o in state["options"]), state

    expect(p.choose_button("A")).to_be_enabled(timeout=30_000)
    state = page.evaluate(PLAYERS_JS)
    assert all(o["ended"] and not o["disabled"] for o in state["options"]), state
    assert all(o["seconds"].startswith("5.0 s") for o in state["options"]), state
    assert posted == []

    p.mark_stale()
    p.choose_button("B").click()
    p.wait_for_next_step()
    assert len(posted) == 1
    assert p.errors == []


def test_reload_mid_query_returns_to_the_same_subquery(new_page, base_url, artifacts):
    page = new_page()
    p = Participant(page, base_url)
    through_practice(p)
    first = p.choose("A")
    assert (first["query_index"], first["subquery"]) == (0, 1)
    before = p.wait_for_choice("subquery")
    assert (before["query_index"], before["subquery"]) == (0, 2)

    page.reload()
    assert p.wait_for_choice("subquery") == before

    # The same Prolific id in a new browser (no cookie, no sessionStorage) resumes too.
    again = Participant(new_page(), base_url, pid=p.pid)
    again.open()
    assert again.wait_for_choice("subquery") == before
    again.page.screenshot(path=artifacts / "subquery-resumed.png")


def test_declining_consent_shows_the_declined_page(new_page, base_url, artifacts):
    page = new_page()
    p = Participant(page, base_url)
    p.open()
    p.decline()
    expect(page.locator("body")).to_have_attribute("data-phase", "declined")
    expect(page.get_by_role("heading", name="Thank you")).to_be_visible()
    page.reload()
    expect(page.locator("body")).to_have_attribute("data-phase", "declined")
    expect(page.get_by_role("button", name="I agree")).to_have_count(0)
    page.screenshot(path=artifacts / "declined.png")


def test_phone_stacks_the_options_and_completes_a_subquery(new_page, base_url, artifacts):
    page = new_page(harness.PHONE, device_scale_factor=2, is_mobile=True, has_touch=True)
    p = Participant(page, base_url)
    through_practice(p, tap=True)
    step = p.wait_for_choice("subquery")

    context, first, second = (
        page.locator(sel).bounding_box()
        for sel in (".context-card", ".option-card >> nth=0", ".option-card >> nth=1")
    )
    assert first["y"] >= context["y"] + context["height"] - 1
    assert second["y"] >= first["y"] + first["height"] - 1
    assert abs(first["x"] - second["x"]) < 2
    assert page.evaluate("document.documentElement.scrollWidth") <= harness.PHONE["width"]
    page.screenshot(path=artifacts / "subquery-phone.png")

    p.choose("B", tap=True)
    after = p.wait_for_choice("subquery")
    assert (after["query_index"], after["subquery"]) == (step["query_index"], 2)
    assert p.errors == []


def test_answer_survives_network_errors_and_503(new_page, base_url, artifacts):
    page, p, step = at_first_subquery(new_page, base_url)

    failures = {"left": 3}
    reached_server = []

    def flaky(route):
        if failures["left"] == 3:
            failures["left"] -= 1
            route.abort("connectionreset")
        elif failures["left"] > 0:
            failures["left"] -= 1
            route.fulfill(status=503, json={"detail": "Service unavailable"})
        else:
            reached_server.append(route.request.post_data_json)
            route.continue_()

    page.route(re.compile(r"/participant/answers$"), flaky)
    p.mark_stale()
    p.choose_button("A").click()
    banner = page.locator("#banner")
    expect(banner).to_contain_text("Reconnecting", timeout=30_000)
    page.screenshot(path=artifacts / "reconnecting.png")
    p.wait_for_next_step()
    expect(banner).to_be_hidden()
    after = p.wait_for_choice("subquery")
    assert (after["query_index"], after["subquery"]) == (step["query_index"], 2)
    assert len(reached_server) == 1
    assert reached_server[0]["choice"] == next(
        o["option"] for o in step["options"] if o["side"] == "left"
    )


def test_a_step_still_being_prepared_is_shown_and_polled(new_page, base_url, artifacts):
    """While the server still computes the next step (state ``preparing``, e.g. right after a
    restart), the page says so and polls until the step is there, without a reload."""
    page, p, step = at_first_subquery(new_page, base_url)
    held = {"left": 2}
    seen = []

    def still_preparing(route):
        if route.request.method == "GET" and held["left"] > 0:
            held["left"] -= 1
            state = route.fetch().json()
            seen.append(state["step"]["kind"])
            state["step"] = {"kind": "preparing"}
            route.fulfill(json=state)
        else:
            route.continue_()

    page.route(re.compile(r"/participant/state$"), still_preparing)
    page.reload()
    expect(page.locator("[data-step-kind=preparing]")).to_contain_text(
        "Preparing your next clips", timeout=30_000
    )
    page.screenshot(path=artifacts / "preparing.png")
    assert p.wait_for_choice("subquery") == step  # after two polls, the real step
    assert held["left"] == 0 and seen == ["subquery", "subquery"]
