"""Supervising through the browser, end to end (Playwright on Debian's chromium against a real
`hilobc serve` with its dashboard): the views update, the scene shows the trajectory, hold-to-
steer turns the car and is logged as manual, a typed prompt changes lane and is logged as
prompt, closing the page in manual mode brakes at once, the training tab starts a round, and
a second browser observes until it is given the wheel. Screenshots go to $HILOBC_E2E_SHOTS
(default: hilobc-e2e in the temporary directory; never into the work tree)."""

import os
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import CHROMIUM
from tests.e2e.test_dashboard_browser import free_port
from tests.e2e.test_serve import serve, stop, wait_for
from tests.e2e.test_teleop_browser import ARGS

pytestmark = [
    pytest.mark.slow,
    pytest.mark.e2e,
    pytest.mark.usefixtures("browser_required"),  # skips, or fails with HILOBC_REQUIRE_BROWSER
]
SHOTS = Path(os.environ.get("HILOBC_E2E_SHOTS") or Path(tempfile.gettempdir()) / "hilobc-e2e")
POLICY = ("autonomous", "takeover_requested")
"""The modes in which the policy drives (the alert may be up after a manual stint)."""


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    db = tmp_path_factory.mktemp("supervise") / "live.db"
    vport = free_port()
    p, url = serve(db, "--trainer", "off", "--viser-port", str(vport), ui=True)
    yield url, vport, db
    stop(p)


@pytest.fixture(scope="module")
def browser(live):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def api(url: str, path: str = "/api/session") -> dict:
    return httpx.get(f"{url}{path}", timeout=5).json()


def post(url: str, path: str, **kw) -> httpx.Response:
    return httpx.post(f"{url}{path}", timeout=5, **kw)


def hand_back(url: str) -> None:
    """Back to autonomous: re-arm a deadman stop and release (a REST client sends no
    heartbeats, so a re-armed car can trip the deadman again before the release lands)."""
    t0 = time.monotonic()
    while (mode := api(url)["mode"]) not in POLICY:
        assert time.monotonic() - t0 < 10, f"stuck in {mode}"
        post(url, "/api/control/rearm" if mode == "deadman" else "/api/control/release")
        time.sleep(0.1)


def to_route(url: str, route: str) -> None:
    """Drive ``route`` from a fresh episode, autonomous."""
    hand_back(url)
    ep = api(url)["episode"]
    # The playlist too: an episode that ends while switching restarts on this route as well.
    r = httpx.put(f"{url}/api/session", json={"route": route, "playlist": [route]}, timeout=5)
    assert r.status_code == 200, r.text
    wait_for(lambda: api(url)["episode"] > ep and api(url)["state"] == "running"
             and api(url)["route"] == route, 60)  # fmt: skip


def dashboard(browser, url: str):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(f"{url}/dashboard/")  # served by the API; viser's own port takes only its proxy
    page.wait_for_selector("[data-mode]", timeout=30000)
    page.wait_for_function("document.querySelectorAll('img').length >= 3", timeout=20000)
    return page


def teleop(browser, url: str, own_machine: bool = True):
    """The teleop page in its own browser context; ``own_machine``: it keeps the focus while
    another page is used (two supervisors at two machines, each looking at their screen)."""
    ctx = browser.new_context()
    page = ctx.new_page()
    if own_machine:
        ctx.new_cdp_session(page).send("Emulation.setFocusEmulationEnabled", {"enabled": True})
    page.goto(f"{url}/teleop")
    page.wait_for_function("!['connecting...', 'disconnected'].includes("
                           "document.getElementById('mode').textContent)", timeout=20000)  # fmt: skip
    page.click("#pad")
    return page


def pixels(png: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def hue(img: np.ndarray, colour: str) -> int:
    """Pixels of the 3D scene (left of the panel) in a colour (lit, so lighter than drawn)."""
    a = img[:, :1000].astype(int)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    mask = {
        "green": (g > r + 60) & (g > b + 30),  # the desired path (0, 230, 120)
        "yellow": (r > 180) & (g > 140) & (b < r - 90),  # the planned route (255, 200, 0)
        # the supervisor's trail (255, 60, 60), not the amber of traffic the ego closes in on
        "red": (r > g + 80) & (r > b + 80) & (g < 120),
    }[colour]
    return int(mask.sum())


def test_views_update_and_the_scene_shows_the_route(live, browser):
    url, vport, _ = live
    page = dashboard(browser, url)
    imgs = page.locator("img:visible")
    views = [
        imgs.nth(i)
        for i in range(imgs.count())
        if (imgs.nth(i).bounding_box() or {}).get("width", 0) > 150
    ]
    assert len(views) == 3  # left, middle, right
    time.sleep(2.0)
    first = [pixels(v.screenshot()) for v in views]
    time.sleep(1.5)
    second = [pixels(v.screenshot()) for v in views]
    for a, b in zip(first, second, strict=True):
        h, w = min(a.shape[0], b.shape[0]), min(a.shape[1], b.shape[1])  # a layout pixel or so
        assert h > 100 and np.abs(a[:h, :w].astype(int) - b[:h, :w].astype(int)).mean() > 0.5
    SHOTS.mkdir(parents=True, exist_ok=True)
    png = page.screenshot(path=str(SHOTS / "dashboard.png"))
    assert hue(pixels(png), "yellow") > 50 and hue(pixels(png), "green") > 50
    assert "km/h" in page.inner_text("body")
    page.close()


def test_hold_to_steer_turns_right_and_is_logged_as_manual(live, browser):
    url, vport, db = live
    dash = dashboard(browser, url)
    page = teleop(browser, url)
    # The route last: tiny-04 ends in ~10 s, which loading the pages must not spend.
    to_route(url, "tiny-04")
    page.keyboard.press("t")
    wait_for(lambda: api(url)["mode"] == "manual", 5)
    # Slow down first (a full right turn at speed leaves the road and ends the episode).
    page.keyboard.down("s")
    wait_for(lambda: api(url)["speed"] < 4.0, 10)
    page.keyboard.up("s")
    page.keyboard.down("w")
    s0 = api(url)
    h0, f0, ep = s0["heading"], s0["frame"], s0["episode_id"]
    page.keyboard.down("d")
    time.sleep(1.0)
    page.keyboard.up("d")
    s = api(url)
    ev = [(e["frame"], e["event"], e["detail"]) for e in api(url, f"/api/episodes/{ep}")["events"]]
    assert s["episode_id"] == ep and s["mode"] == "manual", ("control was lost while steering", ev)
    turned = (s["heading"] - h0 + np.pi) % (2 * np.pi) - np.pi
    assert turned > 0.05, turned  # heading grows clockwise: a right turn (sim.world.control)
    page.keyboard.up("w")
    time.sleep(0.3)
    png = dash.screenshot(path=str(SHOTS / "manual.png"))
    assert hue(pixels(png), "red") > 50  # the trail where the supervisor drove
    page.keyboard.press("r")
    wait_for(lambda: api(url)["mode"] in POLICY, 5)
    wait_for(lambda: api(url, f"/api/episodes/{ep}")["frames_total"] > s["frame"], 10)
    frames = api(url, f"/api/episodes/{ep}?limit=1000")["frames"]
    span = [f for f in frames if f0 <= f["index"] <= s["frame"]]
    assert span and all(f["intervention"] == "manual" and f["a_human"] is not None for f in span)
    assert max(f["a_human"][0] for f in span) > 0.3  # the right steer, as held
    page.context.close()
    dash.close()


def test_the_dashboards_own_pad_holds_a_key_for_5_s_without_a_deadman(live, browser):
    """The pad embedded in the dashboard (not /teleop): take over, hold D for 5 s; the car stays
    in manual and turns. The page has no emulated focus, as a dashboard in a busy desktop."""
    url, _, _ = live
    dash = dashboard(browser, url)
    to_route(url, "short-00")  # long enough for 5 s of steering
    frame = dash.frame_locator("iframe[title=teleop]")
    frame.locator("#mode").wait_for(timeout=40000)
    frame.locator("#pad").click()
    dash.keyboard.press("t")
    wait_for(lambda: api(url)["mode"] == "manual", 5)
    dash.keyboard.down("s")
    wait_for(lambda: api(url)["speed"] < 4.0, 10)
    dash.keyboard.up("s")
    s0 = api(url)
    h0, ep = s0["heading"], s0["episode_id"]
    dash.keyboard.down("d")
    dash.keyboard.down("w")
    time.sleep(1.0)
    dash.keyboard.up("w")  # then coast, still steering: 5 s of D in all
    time.sleep(4.0)
    s = api(url)
    dash.keyboard.up("d")
    ev = [(e["frame"], e["event"], e["detail"]) for e in api(url, f"/api/episodes/{ep}")["events"]]
    assert not [e for e in ev if e[1] == "deadman"], ev
    assert s["episode_id"] == ep and s["mode"] == "manual", ev
    turned = (s["heading"] - h0 + np.pi) % (2 * np.pi) - np.pi
    assert turned > 0.05, turned
    # Left alone, the deadman trips and the pad says why.
    dash.evaluate("document.activeElement && document.activeElement.blur()")
    frame.locator("#pad").evaluate("p => p.blur()")
    wait_for(lambda: api(url)["mode"] == "deadman", 5)
    why = frame.locator("#why")
    why.wait_for(timeout=5000)
    wait_for(lambda: "no input for" in why.inner_text() and "re-arm" in why.inner_text(), 5)
    assert api(url)["mode_reason"].startswith("no input for")
    dash.close()
    hand_back(url)


def test_typed_prompt_changes_lane_and_is_logged_as_prompt(live, browser):
    url, vport, _ = live
    page = dashboard(browser, url)
    to_route(url, "short-03")  # a 570 m highway, starting in the right lane of three
    wait_for(lambda: api(url)["frame"] > 15, 20)
    s0 = api(url)
    assert (s0["route"], s0["lane"]) == ("short-03", 2)
    # viser renders a label beside its input (not a <label for=...>): the input after it.
    box = page.locator("xpath=//*[normalize-space(text())='Prompt']/following::input[1]")
    box.fill("change lane left")
    box.press("Tab")  # viser sends a text input's value debounced: let it land first
    time.sleep(0.5)
    page.get_by_role("button", name="Send prompt").click()
    page.wait_for_function("document.body.innerText.includes(\"prompt: 'change lane left'\")",
                           timeout=5000)  # fmt: skip
    ep = api(url)["episode_id"]
    assert ep == s0["episode_id"], [
        (e["id"], e["route"], e["status"], e["failure"], e["ds"])
        for e in api(url, "/api/episodes")["episodes"][:4]
    ]
    try:
        wait_for(lambda: api(url)["mode"] == "prompt" or api(url)["lane"] == 1, 5)
        wait_for(lambda: api(url)["lane"] == 1, 20)
    except AssertionError:
        raise AssertionError(f"no lane change: {api(url, f'/api/episodes/{ep}')['events']}, "
                             f"now {api(url)}") from None  # fmt: skip
    assert "prompt" in page.inner_text("body")
    try:
        # (After the change the plan's lane is to the right: T may alert, the policy drives.)
        wait_for(lambda: api(url)["mode"] in POLICY, 20)
    except AssertionError:
        ev = api(url, f"/api/episodes/{ep}")["events"]
        raise AssertionError(f"the prompt never finished: {[(e['event'], e['detail']) for e in ev]}"
                             f" now {api(url)}") from None  # fmt: skip
    frames = api(url, f"/api/episodes/{ep}?limit=1000")["frames"]
    pf = [f for f in frames if f["intervention"] == "prompt"]
    events = api(url, f"/api/episodes/{ep}")["events"]
    assert len(pf) >= 15 and {f["prompt"] for f in pf} == {"change lane left"}, [
        (e["event"], e["detail"]) for e in events
    ]
    page.close()


def test_closing_the_page_in_manual_brakes_within_500_ms(live, browser):
    url, _, _ = live
    page = teleop(browser, url)
    page.keyboard.press("t")
    wait_for(lambda: api(url)["mode"] == "manual", 5)
    page.keyboard.down("w")
    wait_for(lambda: (api(url)["a_human"] or [0, 0, 0])[1] > 0.3, 3)
    ep = api(url)["episode_id"]
    page.close()
    wait_for(lambda: api(url)["a_exec"] == [0.0, 0.0, 1.0], 2)
    assert api(url)["mode"] == "deadman"
    # Measured server-side, in frames (a wall clock polled every 0.2 s cannot resolve 500 ms):
    # the socket's close asks for the stop, not the heartbeat timeout, and the brake is on within
    # 7 frames (500 ms at 15 Hz) of the last frame that carried the page's throttle.
    wait_for(lambda: any(e["dst"] == "deadman" for e in api(url, f"/api/episodes/{ep}")["events"]),
             10)  # fmt: skip
    stop_ev = [e for e in api(url, f"/api/episodes/{ep}")["events"] if e["dst"] == "deadman"][-1]
    assert "connection closed" in (stop_ev["detail"] or ""), stop_ev
    wait_for(lambda: api(url, f"/api/episodes/{ep}?limit=1000")["frames_total"] > stop_ev["frame"]
             + 2, 10)  # fmt: skip
    frames = {f["index"]: f for f in api(url, f"/api/episodes/{ep}?limit=1000&offset="
                                              f"{max(0, stop_ev['frame'] - 60)}")["frames"]}  # fmt: skip
    held = [i for i, f in frames.items() if i <= stop_ev["frame"] and f["a_human"]
            and f["a_human"][1] > 0.3]  # fmt: skip
    braked = [i for i, f in frames.items() if i > max(held) and f["a_exec"] == [0.0, 0.0, 1.0]]
    assert held and braked, (stop_ev, sorted(frames))
    assert min(braked) - max(held) <= 7, (max(held), min(braked), stop_ev)
    hand_back(url)


def test_start_training_round_from_the_training_tab(live, browser):
    url, vport, _ = live
    before = {r["id"] for r in api(url, "/api/training/rounds")["rounds"]}
    page = dashboard(browser, url)
    page.get_by_role("tab", name="Training").click()
    page.get_by_role("button", name="Start training round").click()
    wait_for(lambda: {r["id"] for r in api(url, "/api/training/rounds")["rounds"]} - before, 10)
    rounds = [r for r in api(url, "/api/training/rounds")["rounds"] if r["id"] not in before]
    # The earlier tests' manual frames can fill the buffer at any moment: an automatic round
    # queued meanwhile is superseded by the request (cancelled), or queues behind it.
    new = [r for r in rounds if r["trigger"] == "request"]
    assert len(new) == 1 and new[0]["status"] == "queued" and new[0]["queue_position"] == 1, rounds
    assert all(r["trigger"] == "capacity" for r in rounds if r not in new), rounds
    page.wait_for_function("document.body.innerText.includes('round " + str(new[0]["id"]) + "')",
                           timeout=10000)  # fmt: skip
    page.screenshot(path=str(SHOTS / "training.png"))
    httpx.post(f"{url}/api/training/rounds/{new[0]['id']}/cancel", timeout=5)
    page.close()


def test_a_second_browser_observes_until_given_the_wheel(live, browser):
    url, _, _ = live
    a, b = teleop(browser, url), teleop(browser, url)
    # A fresh episode: one that ends mid-test starts the next in autonomous (a tiny route is
    # about 30 s; the slow tier once took over 0.6 s before the route's end).
    to_route(url, "tiny-04")
    a.keyboard.press("t")
    wait_for(lambda: api(url)["mode"] == "manual", 5)
    b.wait_for_function("document.getElementById('info').textContent.includes('observing')",
                        timeout=5000)  # fmt: skip
    b.keyboard.down("d")  # the observer's keys do not drive
    a.keyboard.down("a")
    time.sleep(0.5)
    assert api(url)["a_human"][0] < 0
    b.keyboard.up("d")
    b.keyboard.press("t")  # cannot take the wheel
    b.wait_for_function("document.getElementById('info').textContent.includes('another')",
                        timeout=5000)  # fmt: skip
    b.keyboard.press("q")  # asks for it
    a.wait_for_function("document.getElementById('info').textContent.includes('asks for it')",
                        timeout=5000)  # fmt: skip
    a.keyboard.up("a")
    a.keyboard.press("r")  # hands back
    wait_for(lambda: api(url)["mode"] in POLICY, 5)
    b.keyboard.press("t")  # now b drives
    wait_for(lambda: api(url)["mode"] == "manual", 5)
    b.keyboard.down("d")

    # Right, where a steered left: b's key now drives. Not a fixed size: keyboard steering
    # shrinks with speed (full lock below 5 m/s, 0.017 at 30 m/s), so the bound is half of what
    # b's page asks for at the speed it reads (keySteerNow).
    def b_steers() -> bool:
        steer = (api(url)["a_human"] or [0, 0, 0])[0]
        return steer > 0 and steer >= 0.5 * b.evaluate("keySteerNow()")

    try:
        wait_for(b_steers, 3)
    except AssertionError as e:  # say what was seen: the session and what b's page asked for
        s = api(url)
        raise AssertionError(f"{e}: mode {s['mode']}, a_human {s['a_human']}, speed "
                             f"{s.get('speed')}, b asks {b.evaluate('keySteerNow()')}") from e  # fmt: skip
    b.keyboard.up("d")
    b.keyboard.press("r")
    wait_for(lambda: api(url)["mode"] in POLICY, 5)
    a.context.close()
    b.context.close()
