"""The FastAPI app of the live server, composed: ``create_app(settings)`` includes the routers
of :mod:`server.routes` (session and control, recorded data, training), the dashboard proxy
(``server.dashboard``) and the cockpit (``server.cockpit``), with the middleware: a body limit
(413), CORS when origins are configured, and the trusted-host check outermost. Its lifespan
starts the :class:`server.live.LiveServer` (loop thread, recorder, model watcher, trainer
worker, dashboard) and stops and joins it.

Security (``server.auth``): once ``HILOBC_API_TOKEN`` is set, mutating routes need
``Authorization: Bearer <token>`` and the WebSockets the bearer header or the dashboard's
session cookie; foreign origins and hosts are refused; each WebSocket client has a message
budget (``server.ratelimit``).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from server.auth import LoginAttempts, Sessions
from server.dashboard import router as dashboard_r
from server.routes.common import validation_detail
from server.routes.data import data_r
from server.routes.session import control_r, ops, session_r
from server.routes.training import train_r
from server.settings import Settings
from workflow.records import NotFound, NothingToCancel


class BodyLimit:
    """ASGI middleware: 413 for a body over ``limit`` bytes, declared (Content-Length) or
    streamed (chunked: read here up to the limit, then replayed to the app)."""

    def __init__(self, app, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", []):
            if k == b"content-length" and v.isdigit() and int(v) > self.limit:
                return await _413(send)
        chunks, seen, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] != "http.request":
                chunks.append(msg)
                break
            seen += len(msg.get("body", b""))
            if seen > self.limit:
                return await _413(send)
            chunks.append(msg)
            more = msg.get("more_body", False)
        body = b"".join(m.get("body", b"") for m in chunks if m["type"] == "http.request")
        replay = [{"type": "http.request", "body": body, "more_body": False}]

        async def receive_again():
            return replay.pop() if replay else await receive()

        await self.app(scope, receive_again, send)


async def _413(send) -> None:
    body = b'{"detail":"request body too large"}'
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json")]})  # fmt: skip
    await send({"type": "http.response.body", "body": body})


async def _invalid_request(_request: Request, exc: Exception) -> JSONResponse:
    """422 with where and why for each error. Never the input echoed back: a NaN or a lone
    surrogate in it cannot be serialised (that was a 500), and the client sent it anyway."""
    errors = getattr(exc, "errors", lambda: [])()
    return JSONResponse({"detail": validation_detail(errors)}, status_code=422)


async def _not_found(_request: Request, exc: Exception) -> JSONResponse:
    """A service's ``NotFound`` (no such episode, frame, round, evaluation): 404 with its reason."""
    return JSONResponse({"detail": str(exc)}, status_code=404)


async def _nothing_to_cancel(_request: Request, exc: Exception) -> JSONResponse:
    """A cancel of a round or evaluation that has ended: 409 with its reason."""
    return JSONResponse({"detail": str(exc)}, status_code=409)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app; nothing starts until its lifespan runs (uvicorn, or a TestClient)."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.live import LiveServer
        from server.metrics import LiveMetrics
        from workflow.exports import Exports

        lv = LiveServer(settings)
        app.state.live = lv
        app.state.exports = Exports(settings.db_url, lv.engine)
        app.state.metrics = LiveMetrics(lv)
        lv.loop.on_tick = app.state.metrics.on_tick
        try:
            lv.start()
            yield
        finally:
            await asyncio.to_thread(lv.stop)
            app.state.exports.close()

    app = FastAPI(
        title="HiL-OBC Lab",
        summary="Human-in-the-loop online behaviour cloning: live supervision server",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.sessions = Sessions()
    app.state.login_attempts = LoginAttempts()
    app.add_exception_handler(RequestValidationError, _invalid_request)
    # The routes call services and let their "no such row" and "already ended" errors through.
    app.add_exception_handler(NotFound, _not_found)
    app.add_exception_handler(NothingToCancel, _nothing_to_cancel)
    from server.cockpit import ViewEncoder
    from server.cockpit import router as cockpit_r

    app.state.view_encoder = ViewEncoder()
    for r in (ops, session_r, control_r, data_r, train_r, dashboard_r, cockpit_r):
        app.include_router(r)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["*"], allow_headers=["*"])  # fmt: skip
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    from starlette.middleware.trustedhost import TrustedHostMiddleware

    # Outermost: DNS rebinding (a foreign name resolving to 127.0.0.1 makes its pages
    # same-origin with it) ends here, before any route or socket (400, "Invalid host header").
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts(settings))
    return app


def allowed_hosts(settings: Settings) -> list[str]:
    """Loopback, the bound address (unless a wildcard) and ``HILOBC_ALLOWED_HOSTS``."""
    hosts = ["127.0.0.1", "localhost", "::1", "[::1]", *settings.allowed_hosts]
    if settings.host not in ("0.0.0.0", "::", ""):
        hosts.append(settings.host)
    return hosts
