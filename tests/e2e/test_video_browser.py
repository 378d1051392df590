"""An episode video plays in a browser (issue "open"): the live server records an episode, its
``GET /api/episodes/{id}/video.mp4`` is loaded into a ``<video>`` element in Debian's chromium
(Playwright), and playback advances (``currentTime > 0``, the decoder's size is 768 x 544)."""

import httpx
import pytest

from tests.conftest import CHROMIUM
from tests.e2e.test_serve import serve, stop, wait_for
from tests.e2e.test_teleop_browser import ARGS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.usefixtures("browser_required"),
]


def test_an_episode_video_plays_in_chromium(tmp_path):
    from playwright.sync_api import sync_playwright

    p, url = serve(tmp_path / "live.db", "--trainer", "off", "--model", "none",
                   env={"HILOBC_EPISODE_FRAMES": "60"})  # fmt: skip
    try:

        def finished() -> int | None:
            eps = httpx.get(f"{url}/api/episodes").json()["episodes"]
            done = [e["id"] for e in eps if e["status"] == "finished"]
            return done[0] if done else None

        wait_for(lambda: finished() is not None, 60)
        ep = finished()
        r = httpx.get(f"{url}/api/episodes/{ep}/video.mp4", timeout=120)
        assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"
        assert httpx.get(f"{url}/api/episodes/424242/video.mp4").status_code == 404
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page()
            page.set_content(f'<video id="v" muted autoplay playsinline '
                             f'src="{url}/api/episodes/{ep}/video.mp4"></video>')  # fmt: skip
            page.wait_for_function(
                "() => { const v = document.getElementById('v');"
                " return v.error !== null || v.currentTime > 0.2; }", timeout=60000)  # fmt: skip
            err = page.evaluate("document.getElementById('v').error && "
                                "document.getElementById('v').error.message")  # fmt: skip
            assert not err, f"chromium could not play the video: {err}"
            got = page.evaluate("(() => { const v = document.getElementById('v'); return "
                                "[v.currentTime, v.videoWidth, v.videoHeight, v.duration]; })()")  # fmt: skip
            browser.close()
        t, w, h, dur = got
        assert t > 0.2 and (w, h) == (768, 544) and dur == pytest.approx(60 / 15, abs=0.2), got
    finally:
        stop(p)
