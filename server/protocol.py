"""The HTTP protocol ``hilobc serve`` runs uvicorn with (issue "guard" 10): uvicorn's h11
protocol with a deadline on reading each request.

uvicorn has no timeout for a request whose headers or body never finish: a client that sends
a byte every few seconds keeps its connection (and a file descriptor, and a slot of the event
loop's attention) forever, and every data it sends cancels uvicorn's keep-alive timer. Here
each request must be read in full within ``read_timeout_s`` of the connection opening (or of
the previous response completing); otherwise the connection is closed. A request that has
been read is never cut (a long export download, a WebSocket after its upgrade).
"""

from __future__ import annotations

import asyncio

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

READ_TIMEOUT_S = 10.0
"""Default deadline for reading one request's headers and body [s]."""


def guarded_h11(read_timeout_s: float = READ_TIMEOUT_S) -> type[H11Protocol]:
    """The protocol class for ``uvicorn.run(..., http=...)``."""
    if not read_timeout_s > 0:
        raise ValueError("read_timeout_s must be > 0")

    class GuardedH11(H11Protocol):
        _read_timer: asyncio.TimerHandle | None = None
        cut = 0
        """Connections closed for reading too slowly (class-wide, for tests and metrics)."""

        def _arm(self) -> None:
            self._disarm()
            self._read_timer = self.loop.call_later(read_timeout_s, self._read_timeout)

        def _disarm(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _read_timeout(self) -> None:
            self._read_timer = None
            if self.transport.is_closing():
                return
            if self.conn.their_state in (h11.DONE, h11.MUST_CLOSE, h11.CLOSED):
                return  # read in full: the response may take as long as it takes
            GuardedH11.cut += 1
            self.transport.close()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request on this keep-alive connection

        def handle_websocket_upgrade(self, event: h11.Request) -> None:
            self._disarm()  # the WebSocket protocol takes the transport over
            super().handle_websocket_upgrade(event)

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return GuardedH11
