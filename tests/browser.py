"""Debian's Chromium for the browser tests, launched by Playwright (never a downloaded browser)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
# Headless as root on a closed network: no sandbox, no GPU, and none of Chromium's own traffic.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch_chromium(playwright, args: tuple[str, ...] = ()):
    # A missing browser is a failed set-up, not a reason to skip: make test installs it.
    if not Path(CHROMIUM).exists():
        raise RuntimeError(
            f"no Chromium at {CHROMIUM}: run `make test`, which installs Debian's chromium"
        )
    return playwright.chromium.launch(executable_path=CHROMIUM, args=[*CHROMIUM_ARGS, *args])


@contextmanager
def chromium(expect_timeout_ms: float, args: tuple[str, ...] = ()):
    """A browser for a test module; `expect()` waits this long by default (its own default is
    5 s, apart from the page's). `args`: more Chromium switches (e.g. a trusted certificate)."""
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=expect_timeout_ms)
    try:
        with sync_playwright() as p:
            browser = launch_chromium(p, args)
            try:
                yield browser
            finally:
                browser.close()
    finally:
        expect.set_options(timeout=5000)
