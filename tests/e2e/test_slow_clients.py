"""`hilobc serve` against clients that never finish a request (issue "guard" 10): headers or a
body trickled a byte at a time are cut after the read deadline, while a finished request, a
keep-alive connection and a WebSocket live on."""

import socket
import time

import httpx
import pytest
import websockets.sync.client as ws_client

from tests.e2e.test_serve import serve, stop

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
DEADLINE = 1.5


def trickle(port: int, head: bytes, drip: bytes, for_s: float) -> float | None:
    """Send ``head``, then ``drip`` a byte every 0.3 s; seconds until the server closed the
    connection (None: still open after ``for_s``)."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.settimeout(0.3)
        t0 = time.monotonic()
        s.sendall(head)
        i = 0
        while time.monotonic() - t0 < for_s:
            try:
                if s.recv(4096) == b"":
                    return time.monotonic() - t0
            except TimeoutError:
                pass
            except ConnectionResetError:
                # Closed with a byte of ours unread, the kernel resets instead: cut all the same.
                return time.monotonic() - t0
            try:
                s.sendall(drip[i % len(drip) : i % len(drip) + 1])
            except OSError:
                return time.monotonic() - t0
            i += 1
    return None


def test_trickling_clients_are_cut_and_others_are_not(tmp_path):
    p, url = serve(tmp_path / "live.db", "--trainer", "off",
                   env={"HILOBC_READ_TIMEOUT_S": str(DEADLINE)})  # fmt: skip
    port = int(url.rsplit(":", 1)[1])
    try:
        head = b"GET /api/session HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        cut = trickle(port, head, b"X-Slow: yes\r\n", 6.0)
        assert cut is not None and DEADLINE - 0.2 < cut < DEADLINE + 1.5, cut
        body = (b"POST /api/control/prompt HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                b"Content-Type: application/json\r\nContent-Length: 400\r\n\r\n")  # fmt: skip
        cut = trickle(port, body, b'{"text": "stop"', 6.0)
        assert cut is not None and cut < DEADLINE + 1.5, cut
        # A keep-alive client making requests slower than the deadline is served each time.
        with httpx.Client(base_url=url, timeout=5) as c:
            for _ in range(3):
                assert c.get("/api/session").status_code == 200
                time.sleep(DEADLINE * 0.8)
        # A WebSocket outlives the deadline (its upgrade request was read in full).
        with ws_client.connect(url.replace("http", "ws") + "/api/control/ws") as w:
            time.sleep(DEADLINE * 2)
            w.send('{"type": "heartbeat"}')
            assert w.recv(timeout=5)
    finally:
        stop(p)
