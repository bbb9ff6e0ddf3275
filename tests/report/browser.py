"""Load a report in headless Chromium (Debian's package, driven by Playwright) and inspect it.

Playwright never downloads a browser here: it launches /usr/bin/chromium (or $CHROMIUM)
through ``executable_path``. :func:`chromium_or_skip_reason` says why a browser test
cannot run (no chromium binary, no playwright), so tests skip only for that.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run", "--disable-sync"]


def chromium_path() -> str | None:
    cand = os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    return cand if cand and Path(cand).exists() else None


def chromium_or_skip_reason() -> str | None:
    if chromium_path() is None:
        return "chromium is not installed (apt-get install -y chromium) and could not be found on PATH"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 pip install playwright)"
    return None


def inspect_report(index: Path, *, screenshot: Path | None = None, width: int = 1280, height: int = 900,
                   full_page: bool = False) -> dict:
    """Open ``index`` (file://) and return console messages, page errors, failed requests and the figures' state."""
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="eventsae-chromium-")
    out: dict = {"console": [], "page_errors": [], "failed_requests": [], "requests": []}
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(profile, executable_path=chromium_path(), headless=True,
                                                       args=CHROMIUM_ARGS, viewport={"width": width, "height": height})
            try:
                page = ctx.new_page()
                page.on("console", lambda m: out["console"].append({"type": m.type, "text": m.text}))
                page.on("pageerror", lambda exc: out["page_errors"].append(str(exc)))
                page.on("requestfailed", lambda r: out["failed_requests"].append(r.url))
                page.on("request", lambda r: out["requests"].append(r.url))
                page.goto(Path(index).resolve().as_uri(), wait_until="load")
                out["title"] = page.title()
                out["figures"] = page.eval_on_selector_all(
                    "img[data-figure]",
                    "els => els.map(e => ({id: e.dataset.figure, complete: e.complete, w: e.naturalWidth, h: e.naturalHeight}))")
                out["svg_count"] = page.eval_on_selector_all("svg", "els => els.length")
                out["tables"] = page.eval_on_selector_all("table[data-table]", "els => els.map(e => e.dataset.table)")
                out["not_run"] = page.eval_on_selector_all("[data-not-run]", "els => els.map(e => e.dataset.notRun)")
                out["sections"] = page.eval_on_selector_all("section", "els => els.map(e => [e.id, e.dataset.status])")
                if screenshot is not None:
                    Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(screenshot), full_page=full_page)
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    return out


if __name__ == "__main__":  # python tests/report/browser.py runs/demo/report/index.html docs/report-screenshot.png
    import json
    import sys

    if len(sys.argv) != 3:
        sys.exit("usage: python tests/report/browser.py REPORT_INDEX_HTML SCREENSHOT_PNG")
    reason = chromium_or_skip_reason()
    if reason:
        sys.exit(reason)
    got = inspect_report(Path(sys.argv[1]), screenshot=Path(sys.argv[2]))
    print(json.dumps({k: got[k] for k in ("title", "console", "page_errors", "failed_requests", "figures", "not_run")}, indent=1))
