"""The dashboard's inner door: viser's own WebSocket takes only the API's proxy (issue "guard" 1).

viser checks neither auth nor ``Origin``, and a loopback bind does not keep out a page in the
supervisor's own browser (it may open ``ws://127.0.0.1:<any port>``). So viser listens on a
loopback port that is never published, and every connection to it must carry this process's
secret in the :data:`PROXY_HEADER` request header, which only ``server.dashboard`` sends (a
browser cannot set headers on a WebSocket). A connection without it is closed with 4403 before
viser sees it: the check is viser's first connect callback, which runs before viser reads any
message from the client, and it raises so that viser never starts reading at all (a closed
socket would still hand over frames already buffered).
"""

from __future__ import annotations

import hmac
import logging
import secrets

PROXY_HEADER = "X-HiLOBC-Proxy"
"""The request header the dashboard proxy sets on its upstream connection."""
REFUSED_CODE = 4403


class ProxyRefused(Exception):
    """A connection to viser's port without the proxy secret (raised to stop viser's handler)."""


class _QuietRefusals(logging.Filter):
    """websockets logs a handler exception with its traceback; a refusal is not an error."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, ProxyRefused)


def require_proxy(srv) -> str:  # (viser.ViserServer)
    """Install the check on a started ``ViserServer`` and return the secret the proxy must send.
    Connections made before it was installed are closed (viser's clients reconnect, and the
    reconnection is checked); the panel adds its controls only afterwards, so nothing could be
    pressed in between."""
    ws_server = getattr(srv, "_websock_server", None)
    callbacks = getattr(ws_server, "_client_connect_cb", None)
    live = getattr(ws_server, "_live_connections", None)
    if not isinstance(callbacks, list) or not isinstance(live, dict):
        srv.stop()
        raise RuntimeError(
            "cannot guard viser's WebSocket: its connect callbacks are not where the dashboard "
            "looks for them (a new viser release?); not starting an unguarded dashboard"
        )
    secret = secrets.token_urlsafe(32)
    logging.getLogger("websockets.server").addFilter(_QuietRefusals())

    async def check(conn) -> None:  # (viser.infra.WebsockClientConnection)
        raw = live.get(conn.client_id)
        given = raw.request.headers.get(PROXY_HEADER, "") if raw is not None else ""
        if hmac.compare_digest(given.encode(), secret.encode()):
            return
        live.pop(conn.client_id, None)
        getattr(ws_server, "_client_state_from_id", {}).pop(conn.client_id, None)
        if raw is not None:
            await raw.close(REFUSED_CODE, "open the dashboard through the API server")
        raise ProxyRefused(conn.client_id)

    callbacks.insert(0, check)
    ws_server.disconnect_all_clients()
    return secret
