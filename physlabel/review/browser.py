"""Headless Chromium for the review page's browser tests and screenshots.

The system's Chromium (Debian's `chromium` package) driven by Playwright's Python client;
Playwright's own browser downloads are never used. `python -m physlabel.review.browser WS
OUT` takes the screenshots in docs/ (a review server on a free loopback port, each page).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path

CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]


def chromium_path() -> str | None:
    """The system Chromium ($PHYSLABEL_CHROMIUM wins), or None."""
    env = os.environ.get("PHYSLABEL_CHROMIUM")
    for candidate in [env] if env else CHROMIUM_CANDIDATES:  # a path given is the only one tried
        if Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None if env else shutil.which("chromium")


def missing() -> str | None:
    """Why the browser tests cannot run here, or None when they can."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "Playwright's Python client is not installed (pip install -e '.[test]')"
    if chromium_path() is None:
        if os.environ.get("PHYSLABEL_CHROMIUM"):
            return f"PHYSLABEL_CHROMIUM={os.environ['PHYSLABEL_CHROMIUM']} is not an executable file"
        return "no Chromium installed (apt-get install -y chromium; .ci/run does this)"
    return None


def launch(playwright, user_data_dir: str | Path, *, width: int = 1400, height: int = 900):
    """A persistent context on a fresh profile folder (nothing shared with another run)."""
    return playwright.chromium.launch_persistent_context(
        str(user_data_dir), executable_path=chromium_path(), headless=True, args=FLAGS,
        viewport={"width": width, "height": height})


def screenshots(ws_path: str, out: str) -> None:
    """Screenshots of the queue, an object page with a part selected, and the summary."""
    from playwright.sync_api import sync_playwright

    from physlabel.review.data import queue
    from physlabel.review.server import make_server
    from physlabel.workspace import Workspace

    ws = Workspace.open(ws_path)
    server = make_server(ws, port=0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    first = queue(ws)[0]
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        with sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
            ctx = launch(p, profile)
            page = ctx.new_page()
            page.goto(server.url)
            page.screenshot(path=str(out_dir / "review_queue.png"))
            page.goto(f"{server.url}objects/{first['object_id']}.html#{first['key']}")
            page.wait_for_selector("#detail h2")
            page.screenshot(path=str(out_dir / "review_object.png"), full_page=True)
            page.goto(f"{server.url}summary.html")
            page.screenshot(path=str(out_dir / "review_summary.png"), full_page=True)
            ctx.close()
    finally:
        server.shutdown()
        server.server_close()


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m physlabel.review.browser WS OUT_DIR")
    screenshots(sys.argv[1], sys.argv[2])
