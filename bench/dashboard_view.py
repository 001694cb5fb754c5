"""A dashboard page open in headless Chromium, for the benchmarks and the browser test.

Debian's ``chromium`` package (``make setup`` installs it as root) driven by Playwright through
``executable_path``: Playwright's own browser download is not reachable from these machines. The
flags keep Chromium from reaching for the network by itself; every profile is fresh.

:class:`PageWatcher` keeps a page open on a dashboard while a run goes and samples what the
page costs: the page's JavaScript heap (Chromium's own ``Performance.getMetrics``), the resident
memory of every Chromium process of its profile, and the frames the page has drawn.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from typing import TYPE_CHECKING

import psutil

from bench.ros_loop import _rss_mb

if TYPE_CHECKING:
    from playwright.sync_api import BrowserContext

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def open_browser(
    playwright, profile: str | None = None, viewport: tuple[int, int] = (1400, 800)
) -> BrowserContext:
    """A persistent Chromium context on a fresh profile folder (``profile``: that folder)."""
    if CHROMIUM is None:
        raise RuntimeError("no chromium on PATH: `make setup` installs Debian's chromium as root")
    return playwright.chromium.launch_persistent_context(
        profile or tempfile.mkdtemp(prefix="chromium_profile_"),
        executable_path=CHROMIUM,
        args=CHROMIUM_FLAGS,
        headless=True,
        viewport={"width": viewport[0], "height": viewport[1]},
    )


def processes_with(marker: str) -> list[int]:
    """PIDs whose command line contains ``marker`` (a profile folder: that browser's processes)."""
    out = []
    for process in psutil.process_iter(["cmdline"]):
        if any(marker in arg for arg in process.info["cmdline"] or ()):
            out.append(process.pid)
    return out


class PageWatcher:
    """The dashboard at ``url`` open in a browser of its own; call :meth:`wait` instead of
    sleeping (it lets the page's events through), :meth:`sample` for the figures, then
    :meth:`close`."""

    def __init__(self, url: str, connect_timeout_s: float = 60.0):
        from playwright.sync_api import sync_playwright

        self.profile = tempfile.mkdtemp(prefix="chromium_profile_")
        self._playwright = sync_playwright().start()
        self.context = open_browser(self._playwright, self.profile)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        deadline = time.monotonic() + connect_timeout_s
        while True:  # the dashboard may not listen yet
            try:
                self.page.goto(url)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        self.cdp = self.context.new_cdp_session(self.page)
        self.cdp.send("Performance.enable")

    def wait(self, seconds: float) -> None:
        self.page.wait_for_timeout(seconds * 1000)

    def sample(self) -> dict:
        """JS heap in use [MB], RSS of the browser's processes [MB], frames drawn so far."""
        reply = self.cdp.send("Performance.getMetrics")
        metrics = {m["name"]: m["value"] for m in reply["metrics"]}
        return {
            "js_heap_mb": metrics.get("JSHeapUsedSize", 0.0) / 2**20,
            "browser_rss_mb": sum(_rss_mb(pid) for pid in processes_with(self.profile)),
            "frames": self.page.evaluate("() => window.__dashboard.frames"),
        }

    def close(self) -> None:
        self.context.close()
        self._playwright.stop()
        shutil.rmtree(self.profile, ignore_errors=True)
