"""The dashboard, served by the API (issue "guard" 1): viser's page, its WebSocket proxied to
viser's loopback port, and a login form when a token is configured.

viser itself checks neither a token nor ``Origin``; it listens on loopback and takes only this
proxy (``webui.gate``). Here, each browser connection is checked like the control WebSocket
(``server.auth``: origin, then the bearer header or the login cookie) before a byte reaches
viser, and each client's messages are rate limited (``server.ratelimit``).

* ``GET /dashboard/``: the login form (token configured, not logged in) or viser's client.
* ``POST /dashboard/login``: form fields ``token`` and ``next`` (the page the form was shown
  on, one of :data:`PAGES`); sets the session cookie, 303 to that page.
* ``POST /dashboard/logout``: drops the session.
* ``WS /dashboard/``: viser's protocol (binary msgpack), pumped both ways.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
from functools import cache
from importlib.resources import files
from urllib.parse import parse_qs

from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from server.auth import COOKIE, SESSION_TTL_S, logged_in, origin_ok, token_ok, ws_refusal
from server.ratelimit import CLOSE_CODE as RATE_CLOSE
from server.ratelimit import RateLimit

UI_RATE = 200.0
"""Messages/s a dashboard client may send (viser sends camera moves at display rate and one
message per click or keystroke; 200/s with a burst of 400 is far above a person)."""
MAX_MESSAGE = 50 * 2**20
"""Largest viser message passed either way [bytes] (camera images are a few hundred kB)."""
NO_STORE = {"Cache-Control": "no-store", "X-Frame-Options": "SAMEORIGIN",
            "Referrer-Policy": "same-origin"}  # fmt: skip

router = APIRouter(include_in_schema=False)


@cache
def _viser_page() -> str:
    return files("viser").joinpath("client", "build", "index.html").read_text()


PAGES = ("/dashboard/", "/cockpit", "/teleop")
"""The pages that show the login form; a login returns to the one it came from (an allow-list,
so the form cannot be made to redirect anywhere else)."""


def _page(p: str | None) -> str:
    return p if p in PAGES else PAGES[0]


def login_page(message: str = "", status: int = 200, page: str = PAGES[0]) -> HTMLResponse:
    note = f'<p class="err">{html.escape(message)}</p>' if message else ""
    page = _page(page)
    body = f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><link rel="icon" href="data:,">
<title>HiL-OBC Lab: log in</title><meta name="viewport" content="width=device-width">
<style>body{{font:16px system-ui,sans-serif;max-width:24em;margin:12vh auto;padding:0 1em}}
input,button{{font:inherit;padding:.4em;width:100%;box-sizing:border-box;margin:.3em 0}}
.err{{color:#b00}}</style></head><body><h1>HiL-OBC Lab</h1>
<p>This server needs its API token (<code>HILOBC_API_TOKEN</code>) to supervise.</p>{note}
<form method="post" action="/dashboard/login"><label>Token
<input name="token" type="password" autocomplete="current-password" autofocus required>
</label><input type="hidden" name="next" value="{html.escape(page)}"><button type="submit">Log in</button></form></body></html>"""
    return HTMLResponse(body, status_code=status, headers=NO_STORE)


def _ui_port(conn: Request | WebSocket) -> tuple[int, str] | None:
    ui = getattr(getattr(conn.app.state, "live", None), "ui", None)
    port, secret = getattr(ui, "port", None), getattr(ui, "proxy_secret", None)
    return (port, secret) if port and secret else None


@router.get("/dashboard")
def dashboard_root() -> RedirectResponse:
    return RedirectResponse("/dashboard/", status_code=307)


@router.get("/dashboard/", response_class=HTMLResponse)
def dashboard(request: Request) -> Response:
    if not logged_in(request):
        return login_page()
    if _ui_port(request) is None:
        return HTMLResponse("<!doctype html><p>The dashboard is off (HILOBC_UI=false).</p>",
                            status_code=404, headers=NO_STORE)  # fmt: skip
    return HTMLResponse(_viser_page(), headers=NO_STORE)


@router.post("/dashboard/login")
async def login(request: Request) -> Response:
    settings = request.app.state.settings
    # urlencoded by hand: a small form does not need python-multipart. Parsed first, so every
    # answer (refused, throttled, wrong token) keeps the page the form came from.
    try:
        form = parse_qs((await request.body()).decode("utf-8", "replace"), max_num_fields=4)
    except ValueError:  # more fields than the form has
        return login_page("That is not this page's login form.", 400)
    page = _page((form.get("next") or [None])[0])
    if not origin_ok(settings, request.headers.get("origin"), request.headers.get("host")):
        return login_page("This page may not log in from another site.", 403, page)
    if settings.api_token is None:
        return RedirectResponse(page, status_code=303)
    attempts, client = (
        request.app.state.login_attempts,
        request.client.host if request.client else "?",
    )
    if not attempts.allowed(client):
        resp = login_page("Too many failed logins from here: wait a minute.", 429, page)
        resp.headers["Retry-After"] = "60"
        return resp
    given = (form.get("token") or [None])[0]
    if not token_ok(settings, given) or given is None:
        attempts.failed(client)
        return login_page("That is not this server's token.", 401, page)
    resp = RedirectResponse(page, status_code=303)
    resp.set_cookie(COOKIE, request.app.state.sessions.new(), max_age=int(SESSION_TTL_S),
                    path="/", httponly=True, samesite="strict",
                    secure=request.url.scheme == "https")  # fmt: skip
    return resp


@router.post("/dashboard/logout")
def logout(request: Request) -> Response:
    if not origin_ok(request.app.state.settings, request.headers.get("origin"),
                     request.headers.get("host")):  # fmt: skip
        return login_page("This page may not log out from another site.", 403)
    request.app.state.sessions.drop(request.cookies.get(COOKIE))
    resp = RedirectResponse("/dashboard/", status_code=303)
    resp.delete_cookie(COOKIE, path="/")
    return resp


@router.websocket("/dashboard/")
@router.websocket("/dashboard")
async def dashboard_ws(ws: WebSocket) -> None:
    """viser's WebSocket, checked here and pumped to viser's loopback port."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from webui.gate import PROXY_HEADER

    refusal = ws_refusal(ws)
    target = _ui_port(ws)
    if refusal is None and target is None:
        refusal = (4404, "the dashboard is off (HILOBC_UI=false)")
    if refusal is not None:
        await ws.accept()  # then close: a browser sees the code and reason (see control_ws)
        await ws.close(code=refusal[0], reason=refusal[1])
        return
    port, secret = target
    asked = [p.strip() for p in ws.headers.get("sec-websocket-protocol", "").split(",") if p]
    try:
        upstream = await connect(f"ws://127.0.0.1:{port}/", subprotocols=asked or None,
                                 additional_headers={PROXY_HEADER: secret},
                                 max_size=MAX_MESSAGE, compression=None,
                                 open_timeout=5)  # fmt: skip
    except (OSError, TimeoutError, ConnectionClosed) as e:
        await ws.accept()
        await ws.close(code=1011, reason=f"the dashboard is not answering: {e}"[:120])
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    limit = RateLimit(UI_RATE, 2 * UI_RATE)

    async def down() -> None:  # viser -> browser
        async for msg in upstream:
            if isinstance(msg, bytes):
                await ws.send_bytes(msg)
            else:
                await ws.send_text(msg)

    async def up() -> None:  # browser -> viser
        while True:
            got = await ws.receive()
            if got["type"] == "websocket.disconnect":
                return
            if not limit.take():  # dropped unread; a flood is closed
                if limit.abusive:
                    await ws.close(code=RATE_CLOSE, reason=limit.reason())
                    return
                continue
            data = got.get("bytes")
            await upstream.send(data if data is not None else got.get("text", ""))

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed,
                                     WebSocketDisconnect, RuntimeError):  # fmt: skip
                await t
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # already closed
            await ws.close()
