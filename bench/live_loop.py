"""The live server under load: tick times, overruns and control-to-actuation latency.

Starts the real server (``hilobc serve``, three cameras, MOBC beside the base agent, every frame
recorded, the in-process trainer) on a copy of a database that holds D_Init, so a round has
something to train on, and measures three 60 s phases at 15 Hz in one run:

1. **idle**: the trainer waits;
2. **training**: a round requested over REST trains in the trainer's child process;
3. **swaps**: the served model is swapped every 5 s (``PUT /api/session`` alternating the
   shipped pi_0 and the registry's active model: each is loaded and tested off the loop thread,
   then handed over at the top of a tick).

Throughout, a supervisor holds manual control: a WebSocket client sends its input at 20 Hz
with a sequence number, and every 0.5 s a REST ``POST /api/control/action``. Latency is from
sending an input to receiving the first published frame that applied it (the WebSocket's state
message carries the applied sequence number): an upper bound on control-to-actuation.

    python bench/live_loop.py [--seed-db data/init.db] [--seconds 60]

Goals (issue "server"): tick p99 <= 40 ms and 0 overruns in every phase; p95 latency <= 100 ms.
Writes ``results/live_loop.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _serve  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Latency:
    """Send times by sequence number; a receiver closes them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.sent: dict[int, tuple[float, str]] = {}
        self.done: dict[str, list[float]] = {"ws": [], "rest": []}

    def send(self, seq: int, via: str) -> None:
        with self.lock:
            self.sent[seq] = (time.monotonic(), via)

    def applied(self, seq: int) -> None:
        now = time.monotonic()
        with self.lock:
            for k in [k for k in self.sent if k <= seq]:
                t, via = self.sent.pop(k)
                if k == seq:  # older ones were overtaken by a newer input: not applied
                    self.done[via].append((now - t) * 1e3)


async def supervise(url: str, ws_url: str, seconds: float, lat: Latency, seq0: int) -> int:
    """Hold manual control for ``seconds``: WebSocket input at 20 Hz, REST every 0.5 s."""
    import websockets

    seq = seq0
    async with websockets.connect(ws_url) as ws, httpx.AsyncClient(base_url=url) as http:
        await ws.send(json.dumps({"type": "rearm"}))
        await ws.send(json.dumps({"type": "takeover"}))

        async def receive() -> None:
            async for raw in ws:
                m = json.loads(raw)
                if m.get("type") == "state":
                    lat.applied(int(m["input_seq"]))

        rx = asyncio.create_task(receive())
        t_end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < t_end:
            seq += 1
            throttle = 0.3 if (k // 40) % 2 == 0 else 0.0
            brake = 0.0 if throttle else 0.3
            if k % 10 == 5:
                lat.send(seq, "rest")
                await http.post("/api/control/action", json={"steer": 0.0, "throttle": throttle,
                                                             "brake": brake, "seq": seq})  # fmt: skip
            else:
                lat.send(seq, "ws")
                await ws.send(json.dumps({"type": "input", "steer": 0.0, "throttle": throttle,
                                          "brake": brake, "seq": seq}))  # fmt: skip
            k += 1
            await asyncio.sleep(0.05)
        rx.cancel()
    return seq


def stats(url: str, last: int) -> dict:
    return httpx.get(f"{url}/api/session/stats", params={"last": last}, timeout=10).json()


def pct(a: list[float], q: float) -> float | None:
    return round(float(np.percentile(a, q)), 1) if a else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed-db", default=str(ROOT / "data" / "init.db"),
                    help="a database holding D_Init (copied; the commands in trainer/models/pi0.json made_by)")  # fmt: skip
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--route", default="long-00")
    ap.add_argument("--out", default=str(ROOT / "results" / "live_loop.json"))
    args = ap.parse_args()
    seed = Path(args.seed_db)
    if not seed.is_file():
        sys.exit(f"{seed} not found: collect D_Init first (see trainer/models/pi0.json made_by)")
    tmp = Path(tempfile.mkdtemp(prefix="live-loop-"))
    db = tmp / "live.db"
    print(f"copying {seed} ...", file=sys.stderr)
    shutil.copyfile(seed, db)
    p, url = _serve.start(db, "--route", args.route, "--model", "active",
                          env={"HILOBC_DEADMAN_S": "0.5"})  # fmt: skip
    ws_url = url.replace("http://", "ws://") + "/api/control/ws"
    try:
        time.sleep(3.0)
        n = int(args.seconds * 15)
        phases: dict[str, dict] = {}
        seq = 0

        def phase(name: str, during=None) -> None:
            nonlocal seq
            lat = Latency()
            before = stats(url, 1)
            stop = threading.Event()
            th = threading.Thread(target=during, args=(stop,), daemon=True) if during else None
            if th:
                th.start()
            seq = asyncio.run(supervise(url, ws_url, args.seconds, lat, seq))
            stop.set()
            if th:
                th.join(30)
            after = stats(url, n)
            phases[name] = {
                "ticks": after["ticks"] - before["ticks"],
                "tick_p50_ms": after["tick"]["p50_ms"], "tick_p99_ms": after["tick"]["p99_ms"],
                "tick_max_ms": after["tick"]["max_ms"],
                "overruns": after["overruns"] - before["overruns"],
                "swaps": after["swaps"] - before["swaps"],
                "rate_hz": after["rate_hz"], "recorder_depth": after["recorder_depth"],
                "ws_latency_p50_ms": pct(lat.done["ws"], 50),
                "ws_latency_p95_ms": pct(lat.done["ws"], 95), "ws_samples": len(lat.done["ws"]),
                "rest_latency_p50_ms": pct(lat.done["rest"], 50),
                "rest_latency_p95_ms": pct(lat.done["rest"], 95),
                "rest_samples": len(lat.done["rest"]),
                "overrun_log": [o for o in after.get("overrun_log", [])
                                if o["tick"] > before["ticks"]],
            }  # fmt: skip
            print(f"{name}: {phases[name]}", file=sys.stderr)

        phase("idle")
        rid = httpx.post(f"{url}/api/training/rounds").json()["id"]
        t0 = time.monotonic()
        while httpx.get(f"{url}/api/training/rounds/{rid}").json()["status"] == "queued":
            if time.monotonic() - t0 > 60:
                sys.exit("the trainer did not claim the round")
            time.sleep(0.5)
        phase("training")
        rnd = httpx.get(f"{url}/api/training/rounds/{rid}").json()
        phases["training"]["round"] = {"status": rnd["status"], "phase": rnd["phase"],
                                       "epochs_done": len(rnd["losses"])}  # fmt: skip
        if rnd["status"] in ("queued", "running"):
            httpx.post(f"{url}/api/training/rounds/{rid}/cancel")
            t0 = time.monotonic()
            while httpx.get(f"{url}/api/training/rounds/{rid}").json()["status"] == "running":
                if time.monotonic() - t0 > 120:
                    break
                time.sleep(1)

        def swapper(stop: threading.Event) -> None:
            k = 0
            with httpx.Client(base_url=url, timeout=30) as c:
                while not stop.wait(5.0):
                    c.put("/api/session", json={"model": "pi0" if k % 2 == 0 else "active"})
                    k += 1

        phase("swaps", swapper)
    finally:
        _serve.stop(p)
        shutil.rmtree(tmp, ignore_errors=True)
    res = {"seconds": args.seconds, "route": args.route, "rate_hz": 15, "phases": phases,
           "goals": {"tick_p99_ms": 40, "overruns": 0, "latency_p95_ms": 100},
           "machine": f"{os.cpu_count()} cores"}  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print("| phase | ticks | tick p50 / p99 / max [ms] | overruns | swaps | WS -> frame p50 / p95 [ms] "
          "| REST -> frame p50 / p95 [ms] |\n| --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    for k, v in phases.items():
        print(f"| {k} | {v['ticks']} | {v['tick_p50_ms']} / {v['tick_p99_ms']} / {v['tick_max_ms']} "
              f"| {v['overruns']} | {v['swaps']} | {v['ws_latency_p50_ms']} / {v['ws_latency_p95_ms']} "
              f"| {v['rest_latency_p50_ms']} / {v['rest_latency_p95_ms']} |")  # fmt: skip


if __name__ == "__main__":
    main()
