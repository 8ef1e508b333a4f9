"""Regenerate the README screenshots of the participant view.

    .venv/bin/python tests/browser/make_screenshots.py

Starts the real server on a temporary database (as the browser tests do), takes a participant
through consent, instructions and practice on a laptop (1280×800) and on a phone (390×844), and
saves the first learning sub-query, once both options have played, to
docs/screenshots/participant-subquery.png and docs/screenshots/participant-phone.png.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from playwright.sync_api import sync_playwright  # noqa: E402

from tests.browser import harness  # noqa: E402
from tests.browser.participant import Participant  # noqa: E402


def first_subquery(browser, base_url: str, viewport: dict, path: Path, **options) -> None:
    """Take a new participant to the first learning sub-query and screenshot the viewport."""
    context = browser.new_context(viewport=viewport, **options)
    page = context.new_page()
    p = Participant(page, base_url)
    p.open()
    p.agree()
    p.read_instructions()
    p.wait_for_choice("practice")
    p.choose("A", tap=bool(options.get("has_touch")))
    p.wait_for_choice("subquery")
    page.wait_for_timeout(800)  # let the phone's smooth scroll to the options settle
    page.screenshot(path=path)
    context.close()
    print(f"wrote {path.relative_to(harness.ROOT)}")


def main() -> int:
    if not harness.CHROMIUM.exists():
        print(f"Chromium not found at {harness.CHROMIUM}", file=sys.stderr)
        return 1
    harness.SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    with (
        tempfile.TemporaryDirectory() as tmp,
        harness.study_server(Path(tmp)) as base_url,
        sync_playwright() as playwright,
    ):
        browser = harness.launch_chromium(playwright)
        first_subquery(
            browser, base_url, harness.LAPTOP, harness.SCREENSHOTS / "participant-subquery.png"
        )
        first_subquery(
            browser,
            base_url,
            harness.PHONE,
            harness.SCREENSHOTS / "participant-phone.png",
            device_scale_factor=2,
            is_mobile=True,
            has_touch=True,
        )
        browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
