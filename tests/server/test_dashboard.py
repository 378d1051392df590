"""The dashboard behind the API (issue "guard" 1 and 4): a login form when a token is set, the
session cookie, the WebSocket proxy with its origin and auth checks, viser's own port closed to
anyone but the proxy, no token in any page or message, and a flooding client cut off while the
loop keeps its rate."""

import asyncio
import json
import time
from urllib.parse import quote

import msgspec
import pytest
import viser
import websockets
import zstandard
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.auth import COOKIE
from server.settings import Settings
from tests.server.test_app import wait_for
from webui.gate import PROXY_HEADER

pytestmark = pytest.mark.server
TOKEN = "s3cret-token-xyz"
PROTO = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dash")
    st = Settings(db_url=f"sqlite:///{tmp}/d.db", ui=True, trainer_mode="off",
                  routes=["tiny-00"], models_dir=str(tmp / "m"), auto_rounds=False,
                  api_token=TOKEN, allowed_hosts=["testserver"])  # fmt: skip
    with TestClient(create_app(st)) as c:
        lv = c.app.state.live
        wait_for(lambda: lv.loop.latest.get().state == "running")
        wait_for(lambda: lv.ui is not None and lv.ui.frames_published > 3)
        yield c, lv


def mode(lv) -> str:
    return lv.loop.latest.get().mode


def login(c: TestClient) -> str:
    r = c.post("/dashboard/login", content=f"token={TOKEN}", follow_redirects=False,
               headers={"content-type": "application/x-www-form-urlencoded"})  # fmt: skip
    assert r.status_code == 303, r.text
    sc = r.headers["set-cookie"].lower()
    assert "httponly" in sc and "samesite=strict" in sc
    c.cookies.clear()  # each test says which cookie it sends
    return r.cookies[COOKIE]


def decode(frame: bytes) -> bytes:
    """The msgpack inside one viser frame (16-byte header, zstd payload, raw buffers after)."""
    n = int.from_bytes(frame[8:16], "little")
    return zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n])


CAMERA = msgspec.msgpack.encode({
    "type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 5.0],
    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640,
    "look_at": [0.0, 0.0, 0.0], "up_direction": [0.0, 0.0, 1.0],
})  # fmt: skip
"""What a browser sends first: viser counts a client as connected (and runs its buttons'
callbacks) only once it has reported its camera."""


def press(lv, label: str) -> bytes:
    """The message a browser sends when the supervisor clicks the button ``label``."""
    handles = lv.ui.server.gui._gui_input_handle_from_uuid.values()
    (h,) = [h for h in handles if getattr(h, "label", None) == label]
    return msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": h._impl.uuid,
                                   "updates": {"value": True}})  # fmt: skip


LABELS = {"Re-arm after a deadman stop": "rearm", "Release to the policy": "release"}


def hand_back(lv, click, timeout: float = 10.0) -> None:
    """Back to the policy: re-arm after a deadman stop (nobody steers in these tests, so it can
    follow a takeover within 0.5 s), then release."""
    t0 = time.monotonic()
    while mode(lv) != "autonomous":
        assert time.monotonic() - t0 < timeout, f"stuck in {mode(lv)}"
        click("Re-arm after a deadman stop" if mode(lv) == "deadman" else "Release to the policy")
        time.sleep(0.3)


def test_the_dashboard_wants_a_login_and_never_shows_the_token(served):
    c, _ = served
    c.cookies.clear()
    page = c.get("/dashboard/")
    assert page.status_code == 200 and 'name="token"' in page.text and TOKEN not in page.text
    assert "Viser" not in page.text  # not viser's client before the login
    assert "log in" in c.get("/teleop").text.lower()  # the teleop page too
    bad = c.post("/dashboard/login", content="token=wrong", follow_redirects=False,
                 headers={"content-type": "application/x-www-form-urlencoded"})  # fmt: skip
    assert bad.status_code == 401 and COOKIE not in bad.headers.get("set-cookie", "")
    evil = c.post("/dashboard/login", content=f"token={TOKEN}", follow_redirects=False,
                  headers={"content-type": "application/x-www-form-urlencoded",
                           "origin": "http://evil.example"})  # fmt: skip
    assert evil.status_code == 403 and COOKIE not in evil.headers.get("set-cookie", "")
    # A login returns to the page its form was shown on, and only to one of ours.
    form = {"content-type": "application/x-www-form-urlencoded"}
    assert 'name="next" value="/cockpit"' in c.get("/cockpit").text
    for nxt, to in (("/cockpit", "/cockpit"), ("/teleop", "/teleop"),
                    ("https://evil.example/", "/dashboard/"), ("", "/dashboard/")):  # fmt: skip
        r = c.post("/dashboard/login", content=f"token={TOKEN}&next={quote(nxt, safe='')}",
                   headers=form, follow_redirects=False)  # fmt: skip
        assert r.status_code == 303 and r.headers["location"] == to, (nxt, r.headers)
    refused = c.post("/dashboard/login", content=f"token=wrong&next={quote('/cockpit', safe='')}",
                     headers=form, follow_redirects=False)  # fmt: skip
    assert refused.status_code == 401 and 'name="next" value="/cockpit"' in refused.text
    many = c.post("/dashboard/login", content="a=1&b=2&c=3&d=4&e=5", headers=form)
    assert many.status_code == 400, many.status_code  # was a 500 (parse_qs's field limit)
    c.cookies.clear()
    sid = login(c)
    page = c.get("/dashboard/", cookies={COOKIE: sid})
    assert "<title>Viser</title>" in page.text and TOKEN not in page.text
    assert page.headers["cache-control"] == "no-store"
    teleop = c.get("/teleop", cookies={COOKIE: sid}).text
    assert "/api/control/ws" in teleop and TOKEN not in teleop and "token=" not in teleop
    # The cookie is no REST credential: a page cannot make the browser act through REST.
    assert c.post("/api/control/takeover", cookies={COOKIE: sid}).status_code == 401


@pytest.mark.parametrize(("headers", "code"), [
    ({"origin": "http://evil.example"}, 4403),
    ({}, 4401),
    ({"cookie": f"{COOKIE}=forged"}, 4401),
])  # fmt: skip
def test_the_dashboard_websocket_refuses_foreign_pages_and_strangers(served, headers, code):
    c, lv = served
    c.cookies.clear()
    with (
        c.websocket_connect("/dashboard/", subprotocols=[PROTO], headers=headers) as ws,
        pytest.raises(WebSocketDisconnect) as e,
    ):
        ws.receive_bytes()
    assert e.value.code == code


def test_a_logged_in_dashboard_sees_the_session_and_can_take_over(served):
    c, lv = served
    sid = login(c)
    seen = b""
    with c.websocket_connect("/dashboard/", subprotocols=[PROTO],
                             headers={"cookie": f"{COOKIE}={sid}"}) as ws:  # fmt: skip
        while b"Take over (manual)" not in seen:
            seen += decode(ws.receive_bytes())
        assert TOKEN.encode() not in seen and lv.ui.proxy_secret.encode() not in seen
        assert mode(lv) == "autonomous"
        ws.send_bytes(CAMERA)
        ws.send_bytes(press(lv, "Take over (manual)"))
        # Nobody steers, so the deadman may follow the takeover within 0.5 s.
        wait_for(lambda: mode(lv) in ("manual", "deadman"), 5)
        hand_back(lv, lambda label: ws.send_bytes(press(lv, label)))


async def _direct(port: int, messages: list[bytes], headers: dict) -> int | None:
    """Connect to viser's own port as a page in the supervisor's browser could, send
    ``messages``, and return the close code (None: still open after 1.5 s)."""
    uri = f"ws://127.0.0.1:{port}"
    async with websockets.connect(uri, subprotocols=[PROTO], additional_headers=headers) as ws:
        try:
            for m in messages:
                await ws.send(m)
            async with asyncio.timeout(1.5):
                while True:
                    await ws.recv()
        except websockets.ConnectionClosed as e:
            return e.rcvd.code if e.rcvd else None
        except TimeoutError:
            return None


def test_viser_port_takes_only_the_proxy(served):
    """A page that opens viser's loopback port directly is closed before viser reads a
    message: its press does nothing. The same press with the proxy's secret works (so the
    press is a real one)."""
    _, lv = served
    port, take = lv.ui.port, press(lv, "Take over (manual)")
    evil = {"Origin": "http://evil.example"}
    assert asyncio.run(_direct(port, [CAMERA] + [take] * 3, evil)) == 4403
    assert asyncio.run(_direct(port, [CAMERA, take], {PROXY_HEADER: "guess"})) == 4403
    time.sleep(0.5)
    assert mode(lv) == "autonomous"
    assert asyncio.run(_direct(port, [CAMERA, take], {PROXY_HEADER: lv.ui.proxy_secret})) is None
    wait_for(lambda: mode(lv) in ("manual", "deadman"), 5)
    hand_back(lv, lambda label: lv.control(LABELS[label]))


def test_a_flooding_dashboard_client_is_cut_off_and_the_loop_keeps_its_rate(served):
    c, lv = served
    sid = login(c)
    hz = lv.settings.rate_hz
    with c.websocket_connect("/dashboard/", subprotocols=[PROTO],
                             headers={"cookie": f"{COOKIE}={sid}"}) as ws:  # fmt: skip
        ws.receive_bytes()
        f0, t0 = lv.loop.latest.get().tick, time.monotonic()
        with pytest.raises(WebSocketDisconnect) as e:
            for _ in range(5000):
                ws.send_bytes(CAMERA)
            while time.monotonic() - t0 < 30:  # bounded: a limit that never bites fails
                ws.receive_bytes()
    rate = (lv.loop.latest.get().tick - f0) / (time.monotonic() - t0)
    assert e.value.code == 1008
    assert rate > 0.8 * hz, f"the loop ran at {rate:.1f} of {hz:g} Hz during the flood"


def test_a_flooding_control_client_is_cut_off(served):
    """The control WebSocket's budget (120 messages/s): a flood is told, then closed (1008);
    messages within it pass (the first heartbeat is answered)."""
    c, lv = served
    with c.websocket_connect("/api/control/ws",
                             headers={"Authorization": f"Bearer {TOKEN}"}) as ws:  # fmt: skip
        ws.send_json({"type": "heartbeat"})
        assert ws.receive_json()["type"] in ("ping", "state")
        t0, seen = time.monotonic(), []
        with pytest.raises(WebSocketDisconnect) as e:
            for _ in range(5000):
                ws.send_json({"type": "heartbeat"})
            while time.monotonic() - t0 < 30:
                seen.append(ws.receive_json())
    assert e.value.code == 1008
    assert any(m.get("type") == "error" and "dropped" in m.get("detail", "") for m in seen)
    assert mode(lv) == "autonomous"


def test_a_driver_keeps_the_car_while_an_observer_floods(served):
    """Issue "guard" 4's case: the driver holds the wheel with 20 Hz heartbeats while another
    client floods the control socket. The flood is cut; the driver's input keeps arriving (no
    deadman) and the loop keeps its rate."""
    import threading

    c, lv = served
    auth = {"Authorization": f"Bearer {TOKEN}"}
    hz = lv.settings.rate_hz
    done, flood_code = threading.Event(), []

    def flood() -> None:
        # It sends until it is cut. (A fixed count can be sent slower than twice the limit's
        # rate on a loaded machine, and is then only throttled: the designed behaviour.)
        msg = json.dumps({"type": "input", "steer": 0.9, "throttle": 1.0, "brake": 0.0})
        cut = threading.Event()
        with c.websocket_connect("/api/control/ws", headers=auth) as w:

            def read() -> None:
                try:
                    while True:
                        w.receive_json()
                except WebSocketDisconnect as e:
                    flood_code.append(e.code)
                finally:
                    cut.set()

            r = threading.Thread(target=read, daemon=True)
            r.start()
            while not (cut.is_set() or done.is_set()):
                w.send_text(msg)
            r.join(5)

    with c.websocket_connect("/api/control/ws", headers=auth) as drv:
        drv.send_json({"type": "takeover"})
        wait_for(lambda: mode(lv) == "manual", 5)
        t = threading.Thread(target=flood, daemon=True)
        f0, t0 = lv.loop.latest.get().tick, time.monotonic()
        t.start()
        # The driver holds the wheel for 4 s, and on until the flood is cut (at most 30 s).
        while time.monotonic() - t0 < 4.0 or (t.is_alive() and time.monotonic() - t0 < 30.0):
            drv.send_json({"type": "input", "steer": 0.0, "throttle": 0.0, "brake": 0.3})
            drv.send_json({"type": "heartbeat"})
            assert mode(lv) == "manual", f"the driver lost the car: {mode(lv)}"
            time.sleep(0.05)
        rate = (lv.loop.latest.get().tick - f0) / (time.monotonic() - t0)
        done.set()
        t.join(10)
        assert lv.loop.latest.get().a_human == (0.0, 0.0, 0.3)  # the driver's, not the flood's
        drv.send_json({"type": "release"})
        # The release queues behind the driver's 40 messages/s on the same socket; a loaded
        # machine drains that backlog slower (5 s failed once beside a 2-worker benchmark).
        wait_for(lambda: mode(lv) == "autonomous", 15)
    assert flood_code == [1008]
    assert rate > 0.8 * hz, f"the loop ran at {rate:.1f} of {hz:g} Hz during the flood"


def test_failed_logins_are_limited_per_client(served):
    """Guessing the token at the login form: 10 failed tries, then 429 for a while (the right
    token too, until the bucket refills); another client is not affected."""
    c, _ = served
    form = {"content-type": "application/x-www-form-urlencoded"}
    attempts = c.app.state.login_attempts
    attempts._buckets.clear()  # earlier tests' failed logins
    codes = [c.post("/dashboard/login", content="token=guess", headers=form,
                    follow_redirects=False).status_code for _ in range(12)]  # fmt: skip
    assert codes[:10] == [401] * 10 and codes[10:] == [429, 429], codes
    r = c.post("/dashboard/login", content=f"token={TOKEN}", headers=form, follow_redirects=False)
    assert r.status_code == 429 and r.headers["retry-after"] == "60"
    assert attempts.allowed("10.0.0.9")  # another address
    attempts._buckets.clear()  # the minute has passed
    assert login(c)
