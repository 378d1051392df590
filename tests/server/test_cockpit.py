"""The cockpit (``server.cockpit``): its page and its live WebSocket, with the views as JPEG
in VIEWS order, the HUD, the login and origin checks, and one encoding per frame."""

import json

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.cockpit import ViewEncoder
from tests.server.test_app import settings, wait_for

pytestmark = pytest.mark.server


def frame_of(ws) -> tuple[dict, dict[int, np.ndarray]]:
    """The next HUD message whose three views follow it (a frame without views, while a world
    loads, sends only its HUD)."""
    hud, views = None, {}
    while hud is None or len(views) < 3:
        m = ws.receive()
        if m.get("text") is not None:
            hud, views = json.loads(m["text"]), {}
        elif m.get("bytes") is not None and hud is not None:
            b = m["bytes"]
            views[b[0]] = cv2.imdecode(np.frombuffer(b[1:], np.uint8), cv2.IMREAD_COLOR)
    return hud, views


def test_the_cockpit_streams_the_hud_and_the_three_views(tmp_path):
    with TestClient(create_app(settings(tmp_path))) as c:
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        page = c.get("/cockpit")
        assert page.status_code == 200 and 'title="teleop"' in page.text
        assert "/api/live/ws" in page.text and page.headers["cache-control"] == "no-store"
        lv = c.app.state.live
        with c.websocket_connect("/api/live/ws") as ws:
            hud, views = frame_of(ws)
            assert hud["type"] == "hud" and hud["mode"] == "autonomous"
            assert hud["threshold"] == lv.settings.threshold and hud["route"] == "tiny-00"
            assert {"instruction", "speed", "T", "p_to", "reason", "overloaded"} <= set(hud)
            assert sorted(views) == [0, 1, 2]
            assert all(v.shape == (144, 256, 3) for v in views.values())
            # The same frame as the snapshot, in its colours (RGB there, BGR from the decoder).
            snap = lv.loop.latest.get()
            if snap.tick == hud["tick"]:
                err = np.abs(views[1].astype(int) - snap.views[1][..., ::-1].astype(int)).mean()
                assert err < 6.0, err
            later, _ = frame_of(ws)
            assert later["tick"] > hud["tick"]


def test_the_cockpit_needs_the_login_once_a_token_is_set(tmp_path):
    with TestClient(create_app(settings(tmp_path, api_token="s3cret", model=None))) as c:
        page = c.get("/cockpit")
        assert page.status_code == 200 and 'name="token"' in page.text  # the login form
        for headers, code in (({}, 4401), ({"Origin": "http://evil.example"}, 4403)):
            with (
                pytest.raises(WebSocketDisconnect) as e,
                c.websocket_connect("/api/live/ws", headers=headers) as ws,
            ):
                ws.receive_json()
            assert e.value.code == code
        with c.websocket_connect("/api/live/ws", headers={"Authorization": "Bearer s3cret"}) as ws:
            hud, views = frame_of(ws)
            assert hud["type"] == "hud" and len(views) == 3


def test_views_are_encoded_once_per_frame():
    from workflow.snapshot import Snapshot

    rng = np.random.default_rng(0)
    views = tuple(rng.integers(0, 255, (144, 256, 3), dtype=np.uint8) for _ in range(3))
    s = Snapshot(tick=7, state="running", episode=0, route="r", agent="a", mode="autonomous",
                 views=views)  # fmt: skip
    enc = ViewEncoder()
    a, b = enc.encode(s), enc.encode(s)
    assert all(x is y for x, y in zip(a, b, strict=True))  # the cached bytes, not re-encoded
    assert enc.encode(Snapshot(tick=8, state="loading", episode=0, route="r", agent="a",
                               mode="autonomous")) == []  # fmt: skip
