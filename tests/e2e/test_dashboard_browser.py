"""The viser dashboard in a real browser (Playwright on Debian's chromium) against a real
`hilobc serve` with a token: the login form, then the mode banner and the HUD render and
update, the camera views arrive, and the embedded teleop page connects with the login cookie.
viser's own port, opened directly, shows nothing (it takes only the API's proxy)."""

import socket
import time

import pytest

from tests.conftest import CHROMIUM
from tests.e2e.test_serve import serve, stop
from tests.e2e.test_teleop_browser import ARGS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.usefixtures("browser_required"),  # skips, or fails with HILOBC_REQUIRE_BROWSER
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dashboard_shows_the_live_session(tmp_path):
    from playwright.sync_api import sync_playwright

    vport = free_port()
    token = "e2e-dashboard-token"
    p, url = serve(tmp_path / "live.db", "--trainer", "off", "--viser-port", str(vport),
                   ui=True, env={"HILOBC_API_TOKEN": token})  # fmt: skip
    # The console names the dashboard behind the API, never viser's own port (which refuses
    # a browser that does not come through the API): viser's URL box is kept off it.
    log = (tmp_path / f"serve-{url.rsplit(':', 1)[1]}.log").read_text()
    assert f"{url}/dashboard/" in log and str(vport) not in log, log
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            # viser's port, as a page in this browser could open it: its socket is refused.
            direct = browser.new_page()
            direct.goto(f"http://127.0.0.1:{vport}/")
            time.sleep(5.0)
            assert direct.locator("[data-mode]").count() == 0
            page = browser.new_page()
            page.goto(f"{url}/dashboard/")
            page.fill("input[name=token]", "wrong")
            page.click("button[type=submit]")
            assert "not this server's token" in page.inner_text("body")
            page.fill("input[name=token]", token)
            page.click("button[type=submit]")
            assert token not in page.content()
            page.wait_for_selector("[data-mode]", timeout=30000)
            assert page.locator("[data-mode]").first.get_attribute("data-mode") in (
                "autonomous", "takeover_requested", "loading")  # fmt: skip
            page.wait_for_function(
                "document.body.innerText.includes('km/h') && document.body.innerText.includes('P_to')",
                timeout=20000,
            )
            # The three views arrive as images.
            page.wait_for_function("document.querySelectorAll('img').length >= 3", timeout=20000)
            t1 = page.inner_text("body")
            time.sleep(1.0)
            assert page.inner_text("body") != t1  # the HUD updates live
            # The teleop iframe loads and connects to the control WebSocket.
            frame = page.frame_locator("iframe[title=teleop]")
            frame.locator("#mode").wait_for(timeout=20000)
            t0 = time.monotonic()
            while frame.locator("#mode").inner_text() in ("connecting...", "disconnected"):
                assert time.monotonic() - t0 < 20, "teleop never connected"
                time.sleep(0.2)
            # The base agent drives; T may already ask for a takeover on this route.
            assert frame.locator("#mode").inner_text().split()[0] in ("AUTONOMOUS", "TAKEOVER")
            browser.close()
    finally:
        stop(p)
