"""The cockpit (issue "cockpit" 1): the supervision view on one screen, served by the API.

viser's panel is a side column beside a 3D canvas, which leaves the camera views about 200 px
wide. The cockpit is our own page instead (``webui/cockpit.html``): the mode banner, the three
views large (the middle one at least 640 px wide at 1920 x 1080), the instruction in large
type, speed, T against its threshold, P_to and the teleop pad, all without scrolling. The
viser dashboard stays for the 3D scene, the Training and the Replay tabs.

* ``GET /cockpit``: the page (the login form first, once a token is set).
* ``WS /api/live/ws``: per frame, one JSON text message (:func:`hud`) and the three views as
  binary JPEG messages, each prefixed by one byte: its index in ``sim.vocab.VIEWS``
  order. The pusher waits for each send to be taken by the transport, then sends the newest
  frame: a client that reads slowly skips frames rather than queueing them.
  The socket is checked like the control WebSocket (origin, then token or login cookie); the
  server reads nothing from it but its close.

JPEG encoding is shared: one encoding per view and frame however many cockpits watch
(:class:`ViewEncoder`), off the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from importlib.resources import files

import cv2
import numpy as np
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import HTMLResponse
from starlette.websockets import WebSocketDisconnect

from server.auth import logged_in, ws_refusal
from server.dashboard import NO_STORE, login_page
from workflow.snapshot import Snapshot

JPEG_QUALITY = 85
WAIT_S = 0.5
"""How long the pusher waits for a newer frame before it looks again [s]."""

router = APIRouter(include_in_schema=False)


class ViewEncoder:
    """The latest frame's three views as JPEG bytes, encoded once per frame (locked: every
    cockpit connection asks from its own worker thread)."""

    def __init__(self, quality: int = JPEG_QUALITY) -> None:
        self.quality = quality
        self._lock = threading.Lock()
        self._key: tuple[int, int] | None = None
        self._jpegs: list[bytes] = []

    def encode(self, snap: Snapshot) -> list[bytes]:
        """The views of ``snap`` (RGB) as JPEG; [] when it has none."""
        if snap.views is None:
            return []
        key = (snap.tick, id(snap.views))
        with self._lock:
            if key != self._key:
                params = [cv2.IMWRITE_JPEG_QUALITY, self.quality]
                self._jpegs = [
                    cv2.imencode(".jpg", np.ascontiguousarray(v[..., ::-1]), params)[1].tobytes()
                    for v in snap.views
                ]
                self._key = key
            return list(self._jpegs)


def hud(snap: Snapshot, threshold: float, rate_hz: float, overloaded: bool) -> dict:
    """What the cockpit's banner and HUD show for one frame (speed in m/s, T with the
    threshold it is judged against)."""
    return {"type": "hud", "tick": snap.tick, "frame": snap.frame, "state": snap.state,
            "mode": snap.mode, "reason": snap.mode_reason, "alert": snap.alert,
            "request": snap.request, "route": snap.route, "instruction": snap.instruction,
            "speed": snap.speed, "T": snap.T, "threshold": threshold,
            "t_terms": list(snap.t_terms), "p_to": snap.p_to, "model": snap.model,
            "ds": snap.ds, "rc": snap.rc, "is": snap.is_, "infractions": snap.infractions,
            "rate_hz": rate_hz, "overloaded": overloaded}  # fmt: skip


@router.get("/cockpit", response_class=HTMLResponse)
def cockpit(request: Request) -> HTMLResponse:
    """The cockpit page (viser's dashboard is one link away)."""
    if not logged_in(request):
        return login_page(page="/cockpit")
    return HTMLResponse(files("webui").joinpath("cockpit.html").read_text(), headers=NO_STORE)


@router.websocket("/api/live/ws")
async def live_ws(ws: WebSocket) -> None:
    refusal = ws_refusal(ws)
    await ws.accept()  # then close with the code, so the page can say why (as /api/control/ws)
    if refusal is not None:
        await ws.close(code=refusal[0], reason=refusal[1])
        return
    lv = ws.app.state.live
    enc: ViewEncoder = ws.app.state.view_encoder
    threshold = lv.settings.threshold

    async def drain() -> None:  # the client says nothing; its close ends the pusher
        with contextlib.suppress(WebSocketDisconnect):
            while (await ws.receive())["type"] != "websocket.disconnect":
                pass

    reader = asyncio.create_task(drain())
    tick = -1
    try:
        while not reader.done():
            s = await asyncio.to_thread(lv.loop.latest.wait_newer, tick, WAIT_S)
            if s.tick == tick:
                continue
            tick = s.tick
            st = lv.loop.stats
            await ws.send_json(hud(s, threshold, st.rate_hz, st.overloaded))
            for i, jpg in enumerate(await asyncio.to_thread(enc.encode, s)):
                await ws.send_bytes(bytes([i]) + jpg)
    except (WebSocketDisconnect, RuntimeError):
        pass  # closed mid-send
    finally:
        reader.cancel()
