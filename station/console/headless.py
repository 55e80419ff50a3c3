"""Debian's Chromium, headless, as the console's browser tests and its benchmark start it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def launch(playwright: Any) -> Any:
    """A Playwright ``Browser`` on Debian's chromium (``make`` installs it with apt-get)."""
    return playwright.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
