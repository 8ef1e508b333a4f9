"""A participant driving the study page in Chromium: clicks, waits for clips, reads the screen."""

from __future__ import annotations

import re
import uuid
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.browser.harness import STUDY

# Generous: the server updates the posterior after each answer before it serves the next step.
STEP_TIMEOUT_MS = 30_000
WATCHED = re.compile(r"\bis-watched\b")

CURRENT_JS = """() => {
  const s = document.querySelector("section.query");
  if (!s) return null;
  return {
    kind: s.dataset.stepKind,
    query_index: s.dataset.queryIndex === undefined ? null : Number(s.dataset.queryIndex),
    subquery: s.dataset.subquery === undefined ? null : Number(s.dataset.subquery),
    left: s.dataset.left,
    context: s.querySelector(".context-card").dataset.clipId,
    options: [...s.querySelectorAll(".option-card")].map((c) => ({
      side: c.dataset.side, option: c.dataset.option, clip: c.dataset.clipId,
    })),
  };
}"""


class Participant:
    """One participant on one page; `pid` is their Prolific id."""

    def __init__(self, page: Page, base_url: str, pid: str | None = None, slug: str = STUDY):
        self.page = page
        self.base_url = base_url
        self.slug = slug
        self.pid = pid or f"pw-{uuid.uuid4().hex[:12]}"
        self.errors: list[str] = []
        page.on("pageerror", lambda error: self.errors.append(str(error)))

    def open(self) -> None:
        """Follow the recruiter's study link."""
        url = f"{self.base_url}/s/{self.slug}?PROLIFIC_PID={self.pid}&STUDY_ID=st1&SESSION_ID=se1"
        self.page.goto(url)

    def agree(self) -> None:
        self.page.get_by_role("button", name="I agree").click()

    def decline(self) -> None:
        self.page.get_by_role("button", name="I do not agree").click()

    def read_instructions(self) -> None:
        """Watch the example clip (the button unlocks after it), then go on to the practice."""
        start = self.page.get_by_role("button", name="Start the practice question")
        expect(start).to_be_enabled(timeout=STEP_TIMEOUT_MS)
        start.click()

    def to_learning(self) -> None:
        """From the consent page to the first sub-query: agree, the instructions, the practice."""
        self.agree()
        self.read_instructions()
        self.wait_for_choice("practice")
        self.choose("A")

    def current(self) -> dict | None:
        """The A/B step on screen: kind, query_index, subquery, left, clip ids by side."""
        return self.page.evaluate(CURRENT_JS)

    def wait_for_choice(self, kind: str | None = None) -> dict:
        """Wait for an A/B step (of `kind`) whose choice has unlocked; return `current()`."""
        selector = f"section.query[data-step-kind={kind}]" if kind else "section.query"
        self.page.wait_for_selector(f"{selector}:not([data-stale])", timeout=STEP_TIMEOUT_MS)
        expect(self.choose_button("A")).to_be_enabled(timeout=STEP_TIMEOUT_MS)
        expect(self.choose_button("B")).to_be_enabled()
        return self.current()

    def choose_button(self, label: str):
        return self.page.get_by_role("button", name=f"Choose {label}")

    def mark_stale(self) -> None:
        """Mark the step on screen so the next render can be told apart from it."""
        self.page.evaluate("document.querySelector('#app > section').dataset.stale = '1'")

    def wait_for_next_step(self) -> None:
        self.page.wait_for_function(
            "() => document.querySelector('#app > section:not([data-stale])')",
            timeout=STEP_TIMEOUT_MS,
        )

    def choose(self, label: str = "A", *, tap: bool = False) -> dict:
        """Choose the option shown as `label` (A = left) and wait for the next step; return
        the step answered with the tree option that was posted."""
        step = self.wait_for_choice()
        self.mark_stale()
        button = self.choose_button(label)
        button.tap() if tap else button.click()
        self.wait_for_next_step()
        side = "left" if label == "A" else "right"
        chosen = next(o for o in step["options"] if o["side"] == side)
        return dict(step, chosen=chosen)

    def rate_all(self, value: int = 5, screenshot: Path | None = None) -> None:
        """Watch every rating clip (they play in turn), rate each, submit."""
        page = self.page
        page.wait_for_selector("section.rating", timeout=STEP_TIMEOUT_MS)
        cards = page.locator(".rating-card")
        for i in range(cards.count()):
            expect(cards.nth(i)).to_have_class(WATCHED, timeout=20_000)
            cards.nth(i).locator(f"label[for=rating-{i}-{value}]").click()
        submit = page.get_by_role("button", name="Submit ratings")
        expect(submit).to_be_enabled()
        if screenshot:
            page.screenshot(path=screenshot, full_page=True)
        self.mark_stale()
        submit.click()
        self.wait_for_next_step()

    def completion_code(self) -> str:
        code = self.page.locator(".completion-code")
        expect(code).to_be_visible(timeout=STEP_TIMEOUT_MS)
        return code.inner_text()

    # --- data-quality steps (issue 12): comprehension questions, attention checks ---

    def to_comprehension(self) -> None:
        """Watch the example clip and go on to the comprehension questions."""
        go = self.page.get_by_role("button", name="Continue to the questions")
        expect(go).to_be_enabled(timeout=STEP_TIMEOUT_MS)
        go.click()
        self.page.wait_for_selector("section[data-step-kind=comprehension]")

    def answer_comprehension(self, answers: dict[str, str]) -> None:
        """Tick one option id per question id and send the answers; wait for the next step."""
        for question, option in answers.items():
            self.page.locator(f"input[name=comp-{question}][value={option}]").check()
        send = self.page.get_by_role("button", name="Check my answers")
        expect(send).to_be_enabled()
        self.mark_stale()
        send.click()
        self.wait_for_next_step()

    def choose_option(self, option: str) -> dict:
        """Choose tree option ``option`` ("A" = node 2p+1) wherever it is drawn; wait for the
        next step. Returns the step answered."""
        step = self.wait_for_choice()
        side = next(o["side"] for o in step["options"] if o["option"] == option)
        return self.choose("A" if side == "left" else "B")

    def screen_out_code(self) -> str:
        """The code on the screened-out page."""
        code = self.page.locator(".screen-out-code")
        expect(code).to_be_visible(timeout=STEP_TIMEOUT_MS)
        return code.inner_text()
