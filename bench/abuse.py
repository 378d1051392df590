"""Probe a live server the way an attacker or a broken client would (issue "guard").

Starts the real ``hilobc serve`` on loopback (free ports, a temporary database, an API token,
the dashboard on, the trainer in process), runs each probe below against it, bounded in time,
and prints one row per probe: what was sent, what a hardened server must answer, what it did.

* auth: every mutating REST route without the token (401), a token in the URL (refused), the
  dashboard page and its WebSocket without a login, viser's own port opened directly;
* browsers: a foreign ``Origin`` with the token (403), a foreign ``Host`` (DNS rebinding, 400);
* input: non-finite and mistyped numbers, a lone surrogate (422, never 500), a binary frame and
  deeply nested JSON on the control socket (an error message; the socket stays open);
* load: an observer flooding the control socket while a driver holds the wheel (cut with
  1008; the driver keeps the car; loop rate), three concurrent exports (loop rate), a client
  trickling its headers (cut after the read deadline);
* limits: a second training round, a third evaluation (409);
* the deadman: silence after a takeover brakes within 0.5 s (+ one tick);
* shutdown: SIGTERM with the trainer busy on an evaluation (<= 3 s).

Writes ``results/abuse.json``.

    python bench/abuse.py
"""

from __future__ import annotations

import json
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import viser
import websockets.sync.client as wsc
from websockets.exceptions import ConnectionClosed

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "abuse-bench-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
rows: list[dict] = []


def row(probe: str, want: str, got: str, ok: bool) -> None:
    rows.append({"probe": probe, "expected": want, "observed": got, "ok": bool(ok)})
    print(f"{'ok  ' if ok else 'FAIL'} {probe}: {got}", file=sys.stderr, flush=True)


def ws_close_code(url: str, headers: dict | None = None, proto: list[str] | None = None) -> int:
    try:
        with wsc.connect(url, additional_headers=headers or {}, subprotocols=proto,
                         open_timeout=5) as w:  # fmt: skip
            while True:
                w.recv(timeout=5)
    except ConnectionClosed as e:
        return e.rcvd.code if e.rcvd else 1006
    except TimeoutError:
        return 0


def ticks(url: str) -> float:
    """The loop's tick counter (``/metrics``; frames restart with each episode)."""
    for line in httpx.get(f"{url}/metrics", timeout=5).text.splitlines():
        if line.startswith("hilobc_ticks_total "):
            return float(line.split()[1])
    raise SystemExit("no hilobc_ticks_total in /metrics")


def loop_rate(url: str, during, seconds: float) -> float:
    n0, t0 = ticks(url), time.monotonic()
    during(seconds)
    return (ticks(url) - n0) / (time.monotonic() - t0)


def to_policy(c: httpx.Client) -> None:
    """Back to autonomous from wherever a probe left the car (re-arm, release)."""
    t0 = time.monotonic()
    while (m := c.get("/api/session").json()["mode"]) not in ("autonomous", "takeover_requested"):
        if time.monotonic() - t0 > 15:
            raise SystemExit(f"the car is stuck in {m}")
        c.post("/api/control/rearm" if m == "deadman" else "/api/control/release", headers=AUTH)
        time.sleep(0.1)


def probes(url: str, vport: int | None) -> None:  # noqa: C901, PLR0915
    ws = url.replace("http", "ws")
    c = httpx.Client(base_url=url, timeout=10)
    spec = c.get("/openapi.json").json()["paths"]
    mutating = [(m.upper(), p) for p, ops in spec.items() for m in ops
                if m in ("post", "put", "patch", "delete")]  # fmt: skip
    codes = []
    for m, p in mutating:
        path = (p.replace("{action}", "pause").replace("{round_id}", "1")
                .replace("{version_id}", "1").replace("{eval_id}", "1"))  # fmt: skip
        codes.append(c.request(m, path, json={}).status_code)
    row(f"{len(mutating)} mutating routes, no token", "all 401",
        f"{sum(x == 401 for x in codes)} x 401, others {sorted(set(codes) - {401})}",
        all(x == 401 for x in codes))  # fmt: skip
    r = c.get("/api/dataset/export?table=episodes")
    row("export, no token", "401", str(r.status_code), r.status_code == 401)
    code = ws_close_code(f"{ws}/api/control/ws?token={TOKEN}")
    row("control WS, token in the URL", "4401", str(code), code == 4401)
    page = c.get("/dashboard/").text
    row("dashboard page, not logged in", "login form, no token",
        "login form" if 'name="token"' in page else "viser", 'name="token"' in page
        and TOKEN not in page)  # fmt: skip
    proto = ["viser-v" + viser.__version__]
    code = ws_close_code(f"{ws}/dashboard/", proto=proto)
    row("dashboard WS, not logged in", "4401", str(code), code == 4401)
    code = ws_close_code(f"{ws}/dashboard/", {"Origin": "http://evil.example"}, proto)
    row("dashboard WS, foreign Origin", "4403", str(code), code == 4403)
    if vport:
        code = ws_close_code(f"ws://127.0.0.1:{vport}/", {"Origin": "http://evil.example"}, proto)
        row("viser's port, opened directly", "4403", str(code), code == 4403)
    r = c.post("/api/control/takeover", headers={**AUTH, "Origin": "http://evil.example"})
    row("takeover with the token, foreign Origin", "403", str(r.status_code), r.status_code == 403)
    r = c.post("/api/control/takeover", headers={**AUTH, "Host": "evil.example"})
    row("takeover, foreign Host (DNS rebinding)", "400", str(r.status_code), r.status_code == 400)
    ok_body = c.post("/api/control/action", headers=AUTH,
                     json={"steer": 0.0, "throttle": 0.0, "brake": 0.0}).status_code  # fmt: skip
    bad = [b"NaN", b"Infinity", b"true", b'"0.5"']
    got = [c.post("/api/control/action", headers={**AUTH, "content-type": "application/json"},
                  content=b'{"steer": %s, "throttle": 0, "brake": 0}' % v).status_code
           for v in bad]  # fmt: skip
    row('NaN / Infinity / true / "0.5" as steer (0.0: accepted)', "422 each (200)",
        f"{got} ({ok_body})", got == [422] * 4 and ok_body == 200)  # fmt: skip
    r = c.post("/api/control/prompt", content=b'{"text": "\\ud800"}',
               headers={**AUTH, "content-type": "application/json"})  # fmt: skip
    row("a lone surrogate as prompt", "4xx", str(r.status_code), 400 <= r.status_code < 500)
    with wsc.connect(f"{ws}/api/control/ws", additional_headers=AUTH) as w:
        w.send(b"\x00\x01")
        w.send("[" * 5000 + "]" * 5000)
        seen = []
        t0 = time.monotonic()
        while len([m for m in seen if '"error"' in m]) < 2 and time.monotonic() - t0 < 5:
            seen.append(w.recv(timeout=5))
        w.send('{"type": "heartbeat"}')
        alive = bool(w.recv(timeout=5))
    n_err = len([m for m in seen if '"error"' in m])
    row("binary frame, 5000-deep JSON on the control WS", "2 errors, still open",
        f"{n_err} errors, {'open' if alive else 'closed'}", n_err == 2 and alive)  # fmt: skip

    # The deadman: silence after a takeover.
    with wsc.connect(f"{ws}/api/control/ws", additional_headers=AUTH) as w:
        w.send('{"type": "takeover"}')
        t0 = time.monotonic()
        while c.get("/api/session").json()["mode"] != "manual":
            assert time.monotonic() - t0 < 5
            w.send('{"type": "heartbeat"}')
            time.sleep(0.02)
        t0 = time.monotonic()
        while c.get("/api/session").json()["mode"] != "deadman" and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        dt = time.monotonic() - t0
        row("silence after a takeover", "deadman <= 0.5 s + a tick", f"{dt * 1e3:.0f} ms",
            dt <= 0.5 + 1 / 15 + 0.05)  # fmt: skip
    to_policy(c)

    # A driver holds the wheel while an observer floods.
    flood_code: list[int] = []
    lost: list[str] = []

    def flood_during(seconds: float) -> None:
        done = threading.Event()

        def flood() -> None:
            try:
                with wsc.connect(f"{ws}/api/control/ws", additional_headers=AUTH) as f:
                    for _ in range(20000):
                        f.send('{"type": "input", "steer": 1, "throttle": 1, "brake": 0}')
                    while not done.is_set():
                        f.recv(timeout=5)
            except ConnectionClosed as e:
                flood_code.append(e.rcvd.code if e.rcvd else 1006)
            except (TimeoutError, OSError):
                pass

        with wsc.connect(f"{ws}/api/control/ws", additional_headers=AUTH) as d:
            d.send('{"type": "takeover"}')
            t0 = time.monotonic()
            while c.get("/api/session").json()["mode"] != "manual":
                d.send('{"type": "heartbeat"}')
                time.sleep(0.05)
                if time.monotonic() - t0 > 5:
                    raise SystemExit("the driver's takeover did not land")
            t = threading.Thread(target=flood, daemon=True)
            t.start()
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                d.send('{"type": "input", "steer": 0, "throttle": 0, "brake": 0.3}')
                d.send('{"type": "heartbeat"}')
                m = c.get("/api/session").json()["mode"]
                if m != "manual":
                    lost.append(m)
                time.sleep(0.05)
            done.set()
            d.send('{"type": "release"}')
            t.join(10)
        to_policy(c)

    hz = loop_rate(url, flood_during, 5.0)
    row("an observer floods the control WS (20,000 messages) while a driver drives",
        "flood closed 1008, no deadman, loop >= 12 Hz",
        f"closed {flood_code}, driver lost the car {len(lost)} x, loop {hz:.1f} Hz",
        flood_code == [1008] and not lost and hz >= 12)  # fmt: skip
    time.sleep(0.5)

    # Three clients exporting at once.
    ex_codes: list[int] = []

    def export_during(seconds: float) -> None:
        stop = threading.Event()

        def client() -> None:
            with httpx.Client(base_url=url, timeout=120) as e:
                while not stop.is_set():
                    ex_codes.append(e.get("/api/dataset/export", headers=AUTH).status_code)

        ts = [threading.Thread(target=client, daemon=True) for _ in range(3)]
        for t in ts:
            t.start()
        time.sleep(seconds)
        stop.set()
        for t in ts:
            t.join(120)

    hz = loop_rate(url, export_during, 8.0)
    row(
        "3 clients export at once",
        "200 / 409 only, loop >= 12 Hz",
        f"{sorted(set(ex_codes))}, loop {hz:.1f} Hz",
        set(ex_codes) <= {200, 409} and hz >= 12,
    )

    # A client trickling its headers.
    port = int(url.rsplit(":", 1)[1])
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.settimeout(0.5)
        s.sendall(b"GET /api/session HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        t0, cut = time.monotonic(), None
        while time.monotonic() - t0 < 20:
            try:
                if s.recv(100) == b"":
                    cut = time.monotonic() - t0
                    break
            except TimeoutError:
                pass
            try:
                s.sendall(b"X")
            except OSError:
                cut = time.monotonic() - t0
                break
    row(
        "headers trickled a byte per 0.5 s",
        "cut after the 10 s read deadline",
        "open after 20 s" if cut is None else f"cut after {cut:.1f} s",
        cut is not None,
    )

    # Limits.
    a = c.post("/api/training/rounds", headers=AUTH, json={})
    b = c.post("/api/training/rounds", headers=AUTH, json={})
    row("a second training round", "409", f"{a.status_code}, then {b.status_code}",
        b.status_code == 409)  # fmt: skip
    if a.status_code == 202:
        c.post(f"/api/training/rounds/{a.json()['id']}/cancel", headers=AUTH)
    ev = {"suite": "s5/long-00,s5/long-01", "agent": "expert", "model": None}
    got = [c.post("/api/evaluations", headers=AUTH, json=ev).status_code for _ in range(3)]
    row("three evaluations", "202, 202, 409", str(got), got == [202, 202, 409])


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="hilobc-abuse-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        vport = s.getsockname()[1]
    p, url = _serve.start(tmp / "abuse.db", "--viser-port", str(vport), "--trainer",
                          "inprocess", env={"HILOBC_API_TOKEN": TOKEN}, ui=True)  # fmt: skip
    try:
        probes(url, vport)
        # The trainer is busy on the first evaluation now: SIGTERM.
        t0 = time.monotonic()
        while (
            httpx.get(f"{url}/api/evaluations", timeout=5).json()["evaluations"][-1]["status"]
            != "running"
            and time.monotonic() - t0 < 60
        ):
            time.sleep(0.2)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        p.wait(30)
        dt = time.monotonic() - t0
        row("SIGTERM with the trainer busy", "<= 3 s", f"{dt:.1f} s", dt <= 3.0)
    finally:
        if p.poll() is None:
            _serve.stop(p)
    print("\n| probe | expected | observed | |\n| --- | --- | --- | --- |")
    for r in rows:
        print(
            f"| {r['probe']} | {r['expected']} | {r['observed']} | {'ok' if r['ok'] else 'FAIL'} |"
        )
    out = ROOT / "results" / "abuse.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"\n{sum(r['ok'] for r in rows)} / {len(rows)} probes as expected; wrote {out}")
    sys.exit(0 if all(r["ok"] for r in rows) else 1)


if __name__ == "__main__":
    main()
