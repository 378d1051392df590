"""The hold-to-steer page in a real browser (Playwright on Debian's chromium) against a real
`hilobc serve`: keys held steer and drive the car, release recentres, blur releases."""

import time

import httpx
import pytest

from tests.conftest import CHROMIUM
from tests.e2e.test_serve import serve, stop, wait_for

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip

pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.usefixtures("browser_required"),  # skips, or fails with HILOBC_REQUIRE_BROWSER
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    db = tmp_path_factory.mktemp("teleop") / "live.db"
    p, url = serve(db, "--trainer", "off", "--model", "none")
    yield url
    stop(p)


@pytest.fixture
def page(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page()
        pg.goto(f"{server}/teleop")
        pg.wait_for_function("document.getElementById('mode').textContent !== 'connecting...'")
        yield pg
        browser.close()


def session(url: str) -> dict:
    return httpx.get(f"{url}/api/session", timeout=5).json()


def frames_of(url: str, ep: int) -> list[dict]:
    """The recorded frames of episode ``ep`` (the newest 1000)."""
    n = httpx.get(f"{url}/api/episodes/{ep}?limit=1", timeout=5).json()["frames_total"]
    off = max(0, n - 1000)
    return httpx.get(f"{url}/api/episodes/{ep}?limit=1000&offset={off}", timeout=5).json()["frames"]


def test_hold_to_steer(server, page):
    page.click("#pad")
    page.keyboard.press("t")
    wait_for(lambda: session(server)["mode"] == "manual", 5)
    page.keyboard.down("w")
    wait_for(lambda: (session(server)["a_human"] or [0, 0, 0])[1] > 0.5, 3)
    # Speed-sensitive keys: full key asks for <= 3 m/s^2 sideways (full lock when slow).
    assert page.evaluate("keySteerScale(3)") == 1.0
    assert page.evaluate("keySteerScale(18.6)") == pytest.approx(0.072, abs=0.002)
    page.keyboard.down("d")
    wait_for(lambda: (session(server)["a_human"] or [0, 0, 0])[0] > 0.02, 3)
    time.sleep(0.5)  # past the 0.25 s ramp
    want = page.evaluate("keySteerNow()")  # the sensitivity times the scale at this speed
    assert session(server)["a_human"][0] == pytest.approx(want, abs=0.06), want
    ep = session(server)["episode_id"]
    released = session(server)["frame"]  # the last frame the server ran with D held, at most
    page.keyboard.up("d")
    wait_for(lambda: (session(server)["a_human"] or [1, 0, 0])[0] == 0.0, 3)
    assert session(server)["a_human"][1] > 0.5  # still holding W: the pedals are not scaled
    # Recentred within 300 ms, measured server-side in recorded frames (15 Hz): from the frame
    # the key was released at to the first at centre, at most 5 frames (+1 for the read).
    wait_for(lambda: any(f["a_human"] and f["a_human"][0] == 0.0 and f["a_human"][1] > 0.5
                         for f in frames_of(server, ep)), 10)  # fmt: skip
    steer = [(f["index"], f["a_human"][0]) for f in frames_of(server, ep) if f["a_human"]]
    centre = min(i for i, s in steer if i > released and s == 0.0)
    assert centre - released <= 6, (released, steer)
    page.keyboard.up("w")
    wait_for(lambda: session(server)["a_human"][1] == 0.0, 3)
    page.keyboard.down("Space")
    wait_for(lambda: session(server)["a_human"][2] == 1.0, 3)
    # Focus leaves the page: every key is released at once.
    page.evaluate("window.dispatchEvent(new Event('blur'))")
    wait_for(lambda: session(server)["a_human"] == [0.0, 0.0, 0.0], 3)
    page.keyboard.up("Space")
    page.keyboard.press("r")
    wait_for(lambda: session(server)["mode"] == "autonomous", 5)


def test_a_gamepad_drives_through_the_same_page(server):
    """The Gamepad API (faked in the page: a headless browser has no pad): A takes over, the
    left stick steers, the right trigger is throttle, B releases."""
    from playwright.sync_api import sync_playwright

    fake = """
      window.__pad = {id: 'test pad', axes: [0, 0, 0, 0],
                      buttons: Array.from({length: 16}, () => ({pressed: false, value: 0}))};
      navigator.getGamepads = () => [window.__pad];
    """

    def press(pg, i: int, value: float) -> None:
        pg.evaluate(
            f"window.__pad.buttons[{i}] = {{pressed: {str(value > 0.5).lower()}, value: {value}}}"
        )

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page()
        pg.add_init_script(fake)
        pg.goto(f"{server}/teleop")
        pg.wait_for_function("document.getElementById('mode').textContent !== 'connecting...'")
        pg.click("#pad")
        assert "test pad" in pg.inner_text("#pad-info")
        press(pg, 0, 1.0)  # A
        wait_for(lambda: session(server)["mode"] == "manual", 5)
        press(pg, 0, 0.0)
        pg.evaluate("window.__pad.axes[0] = 0.8")
        press(pg, 7, 0.6)  # right trigger
        wait_for(lambda: (session(server)["a_human"] or [0, 0, 0])[0] == 0.8, 3)
        assert session(server)["a_human"][1] == 0.6
        pg.evaluate("window.__pad.axes[0] = 0.02")  # inside the dead zone: centred
        press(pg, 7, 0.0)
        wait_for(lambda: (session(server)["a_human"] or [1, 1, 1])[:2] == [0.0, 0.0], 3)
        press(pg, 1, 1.0)  # B
        wait_for(lambda: session(server)["mode"] in ("autonomous", "takeover_requested"), 5)
        browser.close()


def test_a_refused_move_stays_on_screen(server, page):
    """A refused message's reason is shown on its own line and outlives the state messages that
    rewrite the info line 15 times a second (it used to be overwritten within one frame)."""
    page.click("#pad")
    wait_for(lambda: session(server)["mode"] == "autonomous", 5)
    page.keyboard.press("r")  # release while nobody drives: an illegal transition
    page.wait_for_function("document.getElementById('err').textContent !== ''", timeout=5000)
    frame0 = page.inner_text("#info")
    time.sleep(1.5)  # about 22 state messages later
    assert page.inner_text("#info") != frame0  # the state kept coming
    err = page.inner_text("#err")
    assert err.startswith("refused:") and "allowed now" in err, err
