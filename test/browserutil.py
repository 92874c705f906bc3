"""Helpers for the tests that drive the operator console in headless Debian chromium."""

from __future__ import annotations

import contextlib
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # DNS rebinding, played: this name resolves to the console's address.
    "--host-resolver-rules=MAP rebind.example 127.0.0.1",
]


@contextlib.contextmanager
def chromium():
    """A headless chromium (playwright's Browser), closed on exit."""
    if not Path(CHROMIUM).is_file():
        raise RuntimeError(f"{CHROMIUM} is missing: `make setup` installs Debian's chromium for the browser tests")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def text(page, selector: str) -> str:
    return page.locator(selector).inner_text()


def wait_text(page, selector: str, pattern: str, timeout_s: float = 10.0) -> str:
    """Wait until the element's text matches the regular expression; return the text. On a
    timeout, an AssertionError names the element, the pattern and the text it showed."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(
            "([sel, pat]) => new RegExp(pat).test(document.querySelector(sel).textContent)",
            arg=[selector, pattern],
            timeout=timeout_s * 1000,
        )
    except PlaywrightTimeout:
        shown = page.evaluate("(sel) => document.querySelector(sel).textContent", selector)
        raise AssertionError(f"{selector} did not match {pattern!r} within {timeout_s} s: it shows {shown!r}") from None
    return text(page, selector)
