"""Who may act on the live server: the token, the dashboard's login sessions and the origin
check, shared by the REST routes, the control WebSocket and the dashboard (``server.dashboard``).

* **Token** (``HILOBC_API_TOKEN``): when set, mutating REST routes need ``Authorization:
  Bearer <token>``, compared in constant time.
* **Sessions**: a browser logs in once at ``/dashboard/`` (a form that posts the token) and
  gets an ``HttpOnly; SameSite=Strict`` cookie holding a random session id. The dashboard's and
  the control WebSocket take the cookie (or the bearer header); REST does not, so no other
  page can make the browser send a cookie-authenticated request. The token itself never goes
  into a URL or a page.
* **Origin**: requests from browsers carry ``Origin``; only the server's own pages (and
  configured CORS origins) may act. ``Host`` is checked before, by the TrustedHost middleware.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from urllib.parse import urlsplit

from fastapi import HTTPException, Request
from starlette.requests import HTTPConnection

from server.ratelimit import RateLimit
from server.settings import Settings

COOKIE = "hilobc_session"
SESSION_TTL_S = 12 * 3600.0
"""A login lasts a supervisor's shift [s]."""


def token_ok(settings: Settings, given: str | None) -> bool:
    want = settings.api_token
    if want is None:
        return True
    return given is not None and hmac.compare_digest(
        given.encode(), want.get_secret_value().encode()
    )


def origin_ok(settings: Settings, origin: str | None, host: str | None) -> bool:
    """Browsers' requests carry Origin: only the server's own pages and configured CORS
    origins may act; a page elsewhere in the supervisor's browser may not drive the car.
    Clients without Origin (curl, scripts) are not browsers."""
    if origin is None:
        return True
    if origin in settings.cors_origins:
        return True
    o = urlsplit(origin)
    if o.hostname is None:
        return False
    own_host = (host or "").rsplit(":", 1)[0].strip("[]")
    local = {"127.0.0.1", "localhost", "::1", settings.host, own_host}
    try:
        port = o.port
    except ValueError:  # "http://x:99999"
        return False
    return o.hostname in local and port in (settings.port, None)


class Sessions:
    """Login sessions of the dashboard (a small locked object: routes add and check)."""

    def __init__(self, ttl_s: float = SESSION_TTL_S) -> None:
        self.ttl_s = ttl_s
        self._lock = threading.Lock()
        self._until: dict[str, float] = {}

    def new(self) -> str:
        sid = secrets.token_urlsafe(32)
        now = time.monotonic()
        with self._lock:
            self._until = {k: t for k, t in self._until.items() if t > now}
            self._until[sid] = now + self.ttl_s
        return sid

    def valid(self, sid: str | None) -> bool:
        if not sid:
            return False
        with self._lock:
            t = self._until.get(sid)
        return t is not None and t > time.monotonic()

    def drop(self, sid: str | None) -> None:
        with self._lock:
            self._until.pop(sid or "", None)


LOGIN_BURST = 10
"""Failed logins a client may make at once ..."""
LOGIN_RATE = 10 / 60.0
"""... and then per second (10 a minute): guessing a long token stays hopeless, a typo does not
lock anyone out for long."""


class LoginAttempts:
    """Failed logins per client address (a small locked object), each a token bucket
    (:class:`server.ratelimit.RateLimit`); at most ``max_clients`` are remembered."""

    def __init__(self, max_clients: int = 4096) -> None:
        self._lock = threading.Lock()
        self._buckets: dict[str, RateLimit] = {}
        self.max_clients = max_clients

    def allowed(self, client: str) -> bool:
        """Whether ``client`` may try now (a refused login spends one try: :meth:`failed`)."""
        with self._lock:
            b = self._buckets.get(client)
        return b is None or b.peek()

    def failed(self, client: str) -> None:
        with self._lock:
            b = self._buckets.get(client)
            if b is None:
                if len(self._buckets) >= self.max_clients:
                    self._buckets.pop(next(iter(self._buckets)))
                b = self._buckets[client] = RateLimit(LOGIN_RATE, LOGIN_BURST)
            b.take()


def bearer(conn: HTTPConnection) -> str | None:
    h = conn.headers.get("authorization", "")
    return h[7:] if h.lower().startswith("bearer ") else None


def logged_in(conn: HTTPConnection) -> bool:
    """No token configured, or the connection carries the token or a live session cookie."""
    settings: Settings = conn.app.state.settings
    if settings.api_token is None:
        return True
    if token_ok(settings, bearer(conn)):
        return True
    return conn.app.state.sessions.valid(conn.cookies.get(COOKIE))


def ws_refusal(conn: HTTPConnection, extra_token: str | None = None) -> tuple[int, str] | None:
    """Why a WebSocket may not connect: (close code, reason), or None. 4403: a foreign origin;
    4401: no token and no session (``extra_token``: a token the client sent another way)."""
    settings: Settings = conn.app.state.settings
    if not origin_ok(settings, conn.headers.get("origin"), conn.headers.get("host")):
        return 4403, "this origin may not control the server"
    if not (logged_in(conn) or token_ok(settings, extra_token) and extra_token is not None):
        if bearer(conn) or extra_token:
            return 4401, "the bearer token is not this server's"
        return 4401, "log in at /dashboard/ or send the bearer token"
    return None


def _refused(got: str | None, missing: str) -> HTTPException:
    """The 401 for a request without a valid token: a typo in the token is told apart from a
    missing one (which token is right is not)."""
    if got:
        return HTTPException(401, "the bearer token is not this server's",
                             {"WWW-Authenticate": 'Bearer error="invalid_token"'})  # fmt: skip
    return HTTPException(401, missing, {"WWW-Authenticate": "Bearer"})


def require_login(request: Request) -> None:
    """For reads that cost the server (an episode video): the bearer token or a dashboard
    session (the Replay tab's link sends the SameSite=Strict cookie)."""
    if not logged_in(request):
        raise _refused(bearer(request), "log in at /dashboard/ or send the bearer token")


def require_token(request: Request) -> None:
    settings: Settings = request.app.state.settings
    if not origin_ok(settings, request.headers.get("origin"), request.headers.get("host")):
        raise HTTPException(403, "requests from this origin may not control the server")
    if not token_ok(settings, bearer(request)):
        raise _refused(bearer(request), "a bearer token is required")
