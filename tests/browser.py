"""Headless Chromium for the real-browser UI test (Debian's chromium driven by Playwright).

`make test` installs chromium as root; elsewhere the test skips and says how to install it.
Never `playwright install`: it downloads a browser, and the machine has no internet for that.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",  # CI runs as root, where chromium's sandbox refuses to start
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_path() -> str:
    """The system chromium, or skip with the command that installs it."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("chromium is not installed: `apt-get install -y chromium` (make test does this as root)")
    return path


@contextmanager
def chromium_page(viewport: tuple[int, int] = (1400, 1000)) -> Iterator:
    """A fresh Playwright page in headless system chromium with downloads allowed."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is a test extra: pip install -e .[test]")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        try:
            context = browser.new_context(
                accept_downloads=True, viewport={"width": viewport[0], "height": viewport[1]}
            )
            yield context.new_page()
        finally:
            browser.close()


def wait_for_clients(server, count: int = 1, timeout: float = 30.0) -> None:
    """Block until ``count`` browsers are registered with the viser server.

    viser registers a browser only after its 3D canvas sends a first camera message; before that no
    callback fires, silently.
    """
    deadline = time.monotonic() + timeout
    while len(server.get_clients()) < count:
        if time.monotonic() > deadline:
            raise AssertionError(f"no browser registered with the viser server within {timeout:.0f} s")
        time.sleep(0.05)
