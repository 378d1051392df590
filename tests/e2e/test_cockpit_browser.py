"""The cockpit in chromium against a real `hilobc serve` (issue "cockpit" 1 and 10): at
1920 x 1080 the middle view is at least 640 px wide and the sides at least half that, and the
banner, the instruction and the teleop pad are on screen without scrolling (also at
1366 x 768); the views update; T on the embedded pad takes over and the banner says so."""

import time

import pytest

from tests.conftest import CHROMIUM
from tests.e2e.test_serve import serve, stop, wait_for
from tests.e2e.test_teleop_browser import ARGS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.usefixtures("browser_required"),  # skips, or fails with HILOBC_REQUIRE_BROWSER
]


def box(page, selector: str) -> dict:
    b = page.locator(selector).bounding_box()
    assert b is not None, selector
    return b


def on_screen(b: dict, w: int, h: int) -> bool:
    return b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= w and b["y"] + b["height"] <= h


def test_the_cockpit_fits_one_screen_and_drives(tmp_path):
    from playwright.sync_api import sync_playwright

    p, url = serve(tmp_path / "live.db", "--trainer", "off")
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            for w, h in ((1920, 1080), (1366, 768)):
                page = browser.new_page(viewport={"width": w, "height": h})
                page.goto(f"{url}/cockpit")
                page.wait_for_function("window.frames_shown >= 6", timeout=30000)
                mid, left, right = box(page, "#v1"), box(page, "#v0"), box(page, "#v2")
                if w == 1920:
                    assert mid["width"] >= 640, mid
                    assert min(left["width"], right["width"]) >= mid["width"] / 2 - 1
                for sel in ("#banner", "#instruction", "#speed", "#m-t", "#m-p",
                            "iframe[title=teleop]", "#v0", "#v1", "#v2"):  # fmt: skip
                    assert on_screen(box(page, sel), w, h), (w, h, sel, box(page, sel))
                assert page.evaluate("document.scrollingElement.scrollHeight") <= h
                assert page.locator("#banner").inner_text().split()[0] in (
                    "AUTONOMOUS", "TAKEOVER")  # fmt: skip
                n = page.evaluate("window.frames_shown")
                time.sleep(1.0)
                assert page.evaluate("window.frames_shown") > n + 6  # the views are live
                page.close()
            # Take over from the cockpit's own pad.
            page = browser.new_page(viewport={"width": 1920, "height": 1080})
            page.goto(f"{url}/cockpit")
            pad = page.frame_locator("iframe[title=teleop]")
            pad.locator("#mode").wait_for(timeout=40000)
            pad.locator("#pad").click()
            page.keyboard.press("t")
            wait_for(lambda: page.locator("#banner").get_attribute("data-mode") == "manual", 10)
            assert page.locator("#mode").inner_text() == "MANUAL"
            page.keyboard.press("r")
            wait_for(lambda: page.locator("#banner").get_attribute("data-mode")
                     in ("autonomous", "takeover_requested"), 10)  # fmt: skip
            browser.close()
    finally:
        stop(p)
