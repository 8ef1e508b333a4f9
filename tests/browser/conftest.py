"""Browser-test fixtures: one real study server per session, Chromium, a fresh context per test.

Without Chromium the tests are skipped, except under CI (`CI=true`), where that is a failure.
"""

from __future__ import annotations

import os

import pytest

from tests.browser import harness

IN_CI = os.environ.get("CI", "").lower() == "true"


def _unavailable(reason: str) -> None:
    if IN_CI:
        pytest.fail(f"{reason} (required when CI=true)", pytrace=False)
    pytest.skip(reason)


# Playwright's assertions wait for their condition 5 s by default, a deadline for a quiet
# machine: the first test of a CI run failed on it while the PostgreSQL pass started on the
# other core. Actions already wait 15 s (new_page); assertions wait as long. A passing
# assertion returns as soon as its condition holds, so this costs nothing when all is well.
EXPECT_TIMEOUT_MS = 30_000


@pytest.fixture(scope="session")
def playwright_sync():
    try:
        from playwright.sync_api import expect, sync_playwright
    except ImportError:
        _unavailable("the playwright package is not installed")
    expect.set_options(timeout=EXPECT_TIMEOUT_MS)
    if not harness.CHROMIUM.exists():
        _unavailable(f"Chromium not found at {harness.CHROMIUM} (apt-get install chromium)")
    with sync_playwright() as playwright:
        yield playwright


@pytest.fixture(scope="session")
def browser(playwright_sync):
    browser = harness.launch_chromium(playwright_sync)
    yield browser
    browser.close()


@pytest.fixture(scope="session")
def base_url(browser, tmp_path_factory):
    """The URL of a running `rdyn serve` with the study "test" (clips at 20× speed).

    RDYN_BROWSER_BASE_URL points the tests at a server already running with such a study.
    """
    if os.environ.get("RDYN_BROWSER_BASE_URL"):
        yield os.environ["RDYN_BROWSER_BASE_URL"].rstrip("/")
        return
    with harness.study_server(tmp_path_factory.mktemp("browser-server")) as url:
        yield url


@pytest.fixture(scope="session")
def artifacts():
    harness.ARTIFACTS.mkdir(exist_ok=True)
    return harness.ARTIFACTS


@pytest.fixture
def new_page(browser):
    """Open pages in fresh browser contexts (own cookies and sessionStorage) of a viewport."""
    contexts = []

    def make(viewport=harness.LAPTOP, **options):
        context = browser.new_context(viewport=viewport, **options)
        context.set_default_timeout(15_000)
        contexts.append(context)
        return context.new_page()

    yield make
    for context in contexts:
        context.close()
