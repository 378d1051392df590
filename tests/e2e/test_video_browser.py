"""Videos play in a browser (issue "open"): the live server records an episode, its
``GET /api/episodes/{id}/video.mp4`` is loaded into a ``<video>`` element in Debian's chromium
(Playwright), and playback advances (``currentTime > 0``, the decoder's size is 768 x 544); so
does the file ``hilobc drive --video`` writes, served as a plain file."""

import functools
import http.server
import subprocess
import sys
import threading
from pathlib import Path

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


ROOT = Path(__file__).resolve().parents[2]


def play(src: str) -> list:
    """Load ``src`` into a muted, autoplaying ``<video>`` in chromium; [currentTime, videoWidth,
    videoHeight, duration] once playback passed 0.2 s (fails on a decoding error)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page()
        page.set_content(f'<video id="v" muted autoplay playsinline src="{src}"></video>')
        page.wait_for_function(
            "() => { const v = document.getElementById('v');"
            " return v.error !== null || v.currentTime > 0.2; }", timeout=60000)  # fmt: skip
        err = page.evaluate("document.getElementById('v').error && "
                            "document.getElementById('v').error.message")  # fmt: skip
        assert not err, f"chromium could not play the video: {err}"
        got = page.evaluate("(() => { const v = document.getElementById('v'); return "
                            "[v.currentTime, v.videoWidth, v.videoHeight, v.duration]; })()")  # fmt: skip
        browser.close()
    return got


def test_a_drive_video_file_plays_in_chromium(tmp_path):
    out = tmp_path / "drive.mp4"
    p = subprocess.run([sys.executable, "-m", "hilobc", "drive", "--route", "tiny-00", "--agent",
                        "weak", "--video", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        t, w, h, dur = play(f"http://127.0.0.1:{httpd.server_address[1]}/drive.mp4")
    finally:
        httpd.shutdown()
        httpd.server_close()
    assert t > 0.2 and (w, h) == (768, 544) and dur > 1.0


def test_an_episode_video_plays_in_chromium(tmp_path):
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
        got = play(f"{url}/api/episodes/{ep}/video.mp4")
        t, w, h, dur = got
        assert t > 0.2 and (w, h) == (768, 544) and dur == pytest.approx(60 / 15, abs=0.2), got
    finally:
        stop(p)
