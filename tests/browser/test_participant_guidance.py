"""What the participant page tells and keeps for a participant (issue 27, item 11, the
participant's side): a warning before leaving mid-session, a reload in the event log, an
immediate retry when the browser is back online, the instructions saying what the clips
draw, a "you" label that never covers the other car, and a favicon."""

from __future__ import annotations

import json

import pytest
from playwright.sync_api import expect

from app.study.config import INSTRUCTIONS_TEXT
from tests.browser.participant import Participant

pytestmark = pytest.mark.timeout(600)


def close_and_collect_dialogs(page) -> list[str]:  # noqa: ANN001
    """Close the page as a participant would (running beforeunload); the dialogs it raised."""
    dialogs: list[str] = []

    def on_dialog(dialog) -> None:  # noqa: ANN001
        dialogs.append(dialog.type)
        dialog.accept()

    page.on("dialog", on_dialog)
    with page.expect_event("close"):
        page.close(run_before_unload=True)
    return dialogs


def test_leaving_mid_session_asks_first_but_not_after_declining(new_page, base_url) -> None:  # noqa: ANN001
    page = new_page()
    p = Participant(page, base_url)
    p.open()
    p.agree()
    expect(page.get_by_role("heading", name="Instructions")).to_be_visible()
    expect(page.locator("body")).to_have_attribute("data-leave-warning", "on")
    assert close_and_collect_dialogs(page) == ["beforeunload"]

    page = new_page()
    p = Participant(page, base_url)
    p.open()
    p.decline()
    expect(page.locator("#app")).to_contain_text("return the study on Prolific")
    expect(page.locator("body")).to_have_attribute("data-leave-warning", "off")
    assert close_and_collect_dialogs(page) == []


def through_practice(p: Participant) -> None:
    p.open()
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A")


def test_a_reload_is_logged_in_the_events_of_the_step_shown_again(new_page, base_url) -> None:  # noqa: ANN001
    page = new_page()
    p = Participant(page, base_url)
    through_practice(p)
    p.wait_for_choice("subquery")
    page.reload()
    p.wait_for_choice("subquery")
    with page.expect_request(lambda r: r.url.endswith("/participant/answers")) as sent:
        p.choose("A")
    events = json.loads(sent.value.post_data)["events"]
    types = [e["type"] for e in events]
    assert types[:2] == ["shown", "reload"], types
    # the next step was shown without a reload: its log has none
    p.wait_for_choice("subquery")
    with page.expect_request(lambda r: r.url.endswith("/participant/answers")) as sent:
        p.choose("A")
    assert "reload" not in [e["type"] for e in json.loads(sent.value.post_data)["events"]]


# Long timers (the retry backoff from its third attempt on) are held, never fired: an answer
# then only goes through if the page retries on the `online` event.
HOLD_LONG_TIMERS = """
(() => {
  const real = window.setTimeout.bind(window);
  window.__held = 0;
  window.setTimeout = (fn, ms, ...args) => {
    if (window.__holdLongTimers && ms >= 2000) { window.__held += 1; return 0; }
    return real(fn, ms, ...args);
  };
})();
"""


def test_back_online_retries_at_once(new_page, base_url) -> None:  # noqa: ANN001
    page = new_page()
    page.add_init_script(HOLD_LONG_TIMERS)
    p = Participant(page, base_url)
    through_practice(p)
    p.wait_for_choice("subquery")
    page.context.set_offline(True)
    page.evaluate("window.__holdLongTimers = true")
    p.mark_stale()
    p.choose_button("A").click()
    expect(page.locator("#banner")).to_contain_text("Reconnecting")
    page.wait_for_function("() => window.__held > 0")  # a retry waits on a long timer
    page.context.set_offline(False)
    p.wait_for_next_step()  # sent on `online`, not by the held timer
    expect(page.locator("#banner")).to_be_hidden()


def test_the_instructions_say_what_the_clips_draw(new_page, base_url, artifacts) -> None:  # noqa: ANN001
    page = new_page()
    p = Participant(page, base_url)
    p.open()
    p.agree()
    app = page.locator("#app")
    for words in (
        'the blue one labelled "you"',
        "the orange car is another driver",
        "The view follows your car",
        "dashed white lines between them",
        "solid white line along each side",
        "light grey shoulder",
        "red dashed line",
        "small orange arrow",
    ):
        assert words in INSTRUCTIONS_TEXT, words
        expect(app).to_contain_text(words)
    expect(app).not_to_contain_text("marked car")
    expect(app.locator(".prose li")).to_have_count(4)
    page.screenshot(path=artifacts / "instructions-explained.png", full_page=True)


# A clip whose other car drives right behind the ego car, where the label used to sit.
LABEL_JS = """() => {
  const steps = 20;
  const ego = [], env = [];
  for (let i = 0; i <= steps; i++) {
    const y = 0.05 * i;
    ego.push([0, y, Math.PI / 2, 0.5]);
    // behind, closing in from 0.25 to 0.16 (clear of a collision), weaving a little
    env.push([0.03 * Math.sin(i / 3), y - 0.25 + 0.0045 * i, Math.PI / 2, 0.5]);
  }
  const box = document.createElement("div");
  box.style.width = "400px"; box.style.height = "500px";
  document.body.appendChild(box);
  const player = new window.RDYN.ClipPlayer(box, { dt: 0.1, ego, env });
  const overlaps = [];
  for (let i = 0; i <= steps; i++) {
    player.seek(i);
    const a = player.egoCar.label.getBoundingClientRect();
    const b = player.envCar.body.querySelector(".car-shell").getBoundingClientRect();
    const hit = a.right > b.left && a.left < b.right && a.bottom > b.top && a.top < b.bottom;
    if (hit) overlaps.push(i);
  }
  player.destroy();
  box.remove();
  return overlaps;
}"""


def test_the_you_label_never_covers_the_other_car(new_page, base_url) -> None:  # noqa: ANN001
    page = new_page()
    Participant(page, base_url).open()
    page.wait_for_function("() => window.RDYN && window.RDYN.ClipPlayer")
    assert page.evaluate(LABEL_JS) == []


def test_the_favicon_is_served_and_linked(new_page, base_url) -> None:  # noqa: ANN001
    page = new_page()
    Participant(page, base_url).open()
    href = page.locator("link[rel=icon]").get_attribute("href")
    assert href == "/static/favicon.svg"
    for path in (href, "/favicon.ico"):
        response = page.request.get(base_url + path)
        assert response.status == 200 and "svg" in response.headers["content-type"], path
