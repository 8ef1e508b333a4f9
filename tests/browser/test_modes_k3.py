"""A study with k = 3 modes, s = 2 and a band transition prior, end to end in real Chromium
(issue 16, "Done when"): consent, practice, the hierarchical queries, one rating item of
k + k + 1 = 7 continuations each watched and rated on a phone, the completion code."""

from __future__ import annotations

import json
import sqlite3
import time

import pytest
from playwright.sync_api import expect

from tests.browser import harness
from tests.browser.participant import STEP_TIMEOUT_MS, WATCHED, Participant

pytestmark = pytest.mark.timeout(600)  # a hang catcher, generous for a busy machine

SLUG = "k3"
N_QUERIES = 2
CONFIG = {
    "modes": 3,
    "subqueries": 2,
    "transition_prior": "band",
    "n_queries": N_QUERIES,
    "n_ratings": 1,
    "samples": 200,
    "planner_restarts": 1,
}
VARIANTS = {"w1", "w2", "w3", "w1_perturbed", "w2_perturbed", "w3_perturbed", "random"}

LAYOUT_JS = """() => {
  const width = window.innerWidth;
  const inside = (el) => {
    const r = el.getBoundingClientRect();
    return r.left >= -1 && r.right <= width + 1;
  };
  const cards = [...document.querySelectorAll(".rating-grid > *")];
  return {
    overflow: document.documentElement.scrollWidth - width,
    cards: cards.length,
    cards_inside: cards.every(inside),
    choices_inside: [...document.querySelectorAll(".scale-choice")].every(inside),
    one_row: [...document.querySelectorAll(".scale-choices")].every((row) => {
      const tops = [...row.children].map((c) => Math.round(c.getBoundingClientRect().top));
      return new Set(tops).size === 1;
    }),
  };
}"""


class K3Participant(Participant):
    """A participant of the k = 3 study."""

    def open(self) -> None:
        url = f"{self.base_url}/s/{SLUG}?PROLIFIC_PID={self.pid}&STUDY_ID=st1&SESSION_ID=se1"
        self.page.goto(url)


@pytest.fixture(scope="module")
def k3_server(browser, tmp_path_factory):  # noqa: ANN001, ANN201
    """A real `rdyn serve` with the k = 3 study; yields (URL, its SQLite file)."""
    tmp = tmp_path_factory.mktemp("browser-k3")
    with harness.study_server(tmp, studies={SLUG: CONFIG}) as url:
        yield url, tmp / "t.sqlite3"


def stored_ratings(database, pid: str) -> list[tuple[str, int]]:  # noqa: ANN001
    with sqlite3.connect(database) as db:
        return db.execute(
            "SELECT r.variant, r.value FROM ratings r JOIN rating_items i ON r.item_id = i.id "
            "JOIN participants p ON i.participant_id = p.id WHERE p.external_id = ?",
            (pid,),
        ).fetchall()


def tap_until_checked(card, radio_id: str) -> None:  # noqa: ANN001
    """Tap a rating's label until its radio is checked. On a CPU-starved CI machine a touch tap
    is sometimes lost (seen 2026-12-25: under three busy loops, 2 runs in 5 ended with the first
    card's radio unchecked and the other six checked; the cause was not pinned down — in five
    runs with a click listener attached every tap arrived and the view was never re-rendered);
    a participant taps again, as the status line asks ("rate 1 more car"), and so does this
    test, at most 3 times."""
    radio = card.locator(f"#{radio_id}")
    for _ in range(3):
        card.locator(f"label[for={radio_id}]").tap()
        try:
            expect(radio).to_be_checked(timeout=5_000)
            return
        except AssertionError:
            continue
    expect(radio).to_be_checked()


def test_a_k3_band_study_runs_end_to_end_on_a_phone(new_page, k3_server, artifacts):
    base_url, database = k3_server
    page = new_page(viewport=harness.PHONE, is_mobile=True, has_touch=True)
    p = K3Participant(page, base_url)
    p.open()
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A", tap=True)

    ending = []  # seconds from a query's last answer to the next step on screen
    for query_index in range(N_QUERIES):
        for subquery in (1, 2):
            step = p.wait_for_choice("subquery")
            assert (step["query_index"], step["subquery"]) == (query_index, subquery)
            progress = f"Query {query_index + 1} of {N_QUERIES} · part {subquery}"
            expect(page.locator(".study-progress-text")).to_have_text(progress)
            t0 = time.perf_counter()
            p.choose("A" if (query_index + subquery) % 2 else "B", tap=True)
            if subquery == 2:
                ending.append(time.perf_counter() - t0)

    page.wait_for_selector("section.rating", timeout=STEP_TIMEOUT_MS)
    cards = page.locator(".rating-card")
    expect(cards).to_have_count(len(VARIANTS))
    values = {}
    for i in range(cards.count()):
        expect(cards.nth(i)).to_have_class(WATCHED, timeout=20_000)
        value = i % 7 + 1
        tap_until_checked(cards.nth(i), f"rating-{i}-{value}")
        values[cards.nth(i).get_attribute("data-rating-id")] = value
    layout = page.evaluate(LAYOUT_JS)
    assert layout["overflow"] <= 0, layout  # no sideways scrolling with 7 clips on a phone
    assert layout["cards"] == len(VARIANTS) + 1 and layout["cards_inside"], layout
    assert layout["choices_inside"] and layout["one_row"], layout
    submit = page.get_by_role("button", name="Submit ratings")
    expect(submit).to_be_enabled()
    page.screenshot(path=artifacts / "rating-k3-phone.png", full_page=True)
    p.mark_stale()
    submit.tap()
    p.wait_for_next_step()
    assert p.completion_code().strip()
    assert p.errors == []

    stored = stored_ratings(database, p.pid)
    assert {variant for variant, _ in stored} == VARIANTS  # every clip of the item rated
    assert sorted(v for _, v in stored) == sorted(values.values())
    (artifacts / "k3-query-ending-seconds.json").write_text(json.dumps(ending))
