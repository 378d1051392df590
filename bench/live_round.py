"""A live round from the request to its decision, while the loop keeps driving at 15 Hz.

The cockpit's goal (issue "cockpit"): a smoke round requested in the live server reaches its
promotion decision in <= 15 min on this machine while the loop holds 15 Hz. This runs it:

1. D_Init: ``hilobc collect --suite smoke --seed 1 --agent expert`` into a fresh database
   (or a copy of ``--seed-db``);
2. the real ``hilobc serve`` (three cameras, the base agent beside the shipped pi_0, every
   frame recorded, the in-process trainer, the round options of ``--env``);
3. a supervisor takes over ``--takeovers`` times for ``--supervise-s`` seconds each (WebSocket
   input at 20 Hz, weaving), so the round has intervention frames to learn from; meanwhile the
   trainer validates the served model (the server's prevalidation, on unless
   ``--no-prevalidate``), and the bench waits for it to finish, as a supervisor driving would;
4. ``POST /api/training/rounds``, then every 5 s the round (phase, elapsed, ETA, validation
   progress) and the loop's counters, until the round ends.

    python bench/live_round.py [--agent weak] [--env HILOBC_ROUND_FREEZE_TRUNK=true]

Prints a table per phase (minutes, the loop's rate and tick p99, overruns) and writes
``results/live_round.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _serve  # noqa: E402

from storage.models import ROUND_STATUS  # noqa: E402

ENDED = tuple(s for s in ROUND_STATUS if s not in ("queued", "running"))

ROOT = Path(__file__).resolve().parents[1]


async def supervise(ws_url: str, seconds: float) -> None:
    """Take over, weave for ``seconds`` (WebSocket input at 20 Hz), hand back."""
    import websockets

    async with websockets.connect(ws_url) as ws:
        await ws.send(json.dumps({"type": "rearm"}))
        await ws.send(json.dumps({"type": "takeover"}))
        t0 = time.monotonic()
        seq = 0
        while (t := time.monotonic() - t0) < seconds:
            seq += 1
            await ws.send(json.dumps({"type": "input", "steer": 0.15 * math.sin(t), "seq": seq,
                                      "throttle": 0.3, "brake": 0.0}))  # fmt: skip
            await asyncio.sleep(0.05)
        await ws.send(json.dumps({"type": "release"}))
        await asyncio.sleep(0.5)


def wait_prevalidation(http: httpx.Client, t_up: float, first: dict, limit_s: float) -> dict:
    """Wait for the served model's validation (queued by the server at start) to end: its
    status and minutes since the server came up, and the loop's overruns since then (``first``:
    the loop's counters when it came up)."""
    from workflow.evaluations import PREVALIDATION

    while time.monotonic() - t_up < limit_s:
        evs = http.get("/api/evaluations").json()["evaluations"]
        pre = [e for e in evs if e["suite"] == PREVALIDATION]
        if pre and pre[0]["status"] not in ("queued", "running"):
            break
        if not pre and time.monotonic() - t_up > 60:
            break  # none was queued (the model's validation was kept already)
        time.sleep(2.0)
    s = http.get("/api/session/stats").json()
    ticks, over = s["ticks"] - first["ticks"], s["overruns"] - first["overruns"]
    out = {"status": pre[0]["status"] if pre else None,
           "minutes_after_start": round((time.monotonic() - t_up) / 60, 2),
           "overrun_pct": round(100 * over / max(1, ticks), 2), "ticks": ticks}  # fmt: skip
    print(f"prevalidation: {out}", file=sys.stderr)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="weak")
    ap.add_argument("--route", default="long-00")
    ap.add_argument("--seed-db", default=None, help="a database holding D_Init (copied)")
    ap.add_argument("--takeovers", type=int, default=4)
    ap.add_argument("--supervise-s", type=float, default=15.0)
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="server settings for the round, e.g. HILOBC_ROUND_FREEZE_TRUNK=true")  # fmt: skip
    ap.add_argument(
        "--no-prevalidate",
        action="store_true",
        help="no validation of the served model before the request",
    )
    ap.add_argument("--limit-min", type=float, default=90.0, help="give up after this long")
    ap.add_argument("--out", default=str(ROOT / "results" / "live_round.json"))
    args = ap.parse_args()
    env = dict(kv.split("=", 1) for kv in args.env)
    tmp = Path(tempfile.mkdtemp(prefix="live-round-"))
    db = tmp / "live.db"
    res: dict = {"agent": args.agent, "route": args.route, "env": env,
                 "machine": f"{os.cpu_count()} cores"}  # fmt: skip
    try:
        t0 = time.monotonic()
        if args.seed_db:
            shutil.copyfile(args.seed_db, db)
        else:
            print("collecting D_Init (smoke, expert) ...", file=sys.stderr)
            subprocess.run([sys.executable, "-m", "hilobc", "collect", "--suite", "smoke",
                            "--seed", "1", "--agent", "expert", "--db", f"sqlite:///{db}"],
                           cwd=ROOT, check=True, stdout=subprocess.DEVNULL)  # fmt: skip
        res["d_init_min"] = round((time.monotonic() - t0) / 60, 2)
        pre_env = {"HILOBC_ROUND_PREVALIDATE": "false" if args.no_prevalidate else "true"}
        p, url = _serve.start(db, "--route", args.route, "--agent", args.agent, "--model",
                              "active", env={"HILOBC_DEADMAN_S": "0.5", **pre_env, **env})  # fmt: skip
        t_up = time.monotonic()
        ws_url = url.replace("http://", "ws://") + "/api/control/ws"
        http = httpx.Client(base_url=url, timeout=30)
        first = http.get("/api/session/stats").json()
        try:
            for _ in range(args.takeovers):
                asyncio.run(supervise(ws_url, args.supervise_s))
                time.sleep(2.0)
            if not args.no_prevalidate:
                res["prevalidation"] = wait_prevalidation(http, t_up, first, args.limit_min * 60)
            st = http.get("/api/session/stats").json()
            res["intervention_frames"] = st["intervention_frames"]
            rid = http.post("/api/training/rounds").json()["id"]
            t_req = time.monotonic()
            samples: list[dict] = []
            last = http.get("/api/session/stats").json()
            while True:
                time.sleep(5.0)
                r = http.get(f"/api/training/rounds/{rid}").json()
                s = http.get("/api/session/stats", params={"last": 75}).json()
                pr = r.get("progress") or {}
                samples.append({
                    "t_s": round(time.monotonic() - t_req, 1), "status": r["status"],
                    "phase": r["phase"] or r["status"], "eta_s": r["eta_s"],
                    "routes_done": pr.get("routes_done"), "routes_total": pr.get("routes_total"),
                    "rate_hz": s["rate_hz"], "tick_p99_ms": s["tick"]["p99_ms"],
                    "ticks": s["ticks"] - last["ticks"], "overruns": s["overruns"] - last["overruns"],
                })  # fmt: skip
                last = s
                print(f"{samples[-1]}", file=sys.stderr)
                if r["status"] in ENDED or time.monotonic() - t_req > args.limit_min * 60:
                    break
            res |= {"round": {k: r.get(k) for k in ("id", "status", "summary", "error",
                                                     "elapsed_s", "dataset")},
                    "request_to_end_min": round((time.monotonic() - t_req) / 60, 2),
                    "samples": samples}  # fmt: skip
        finally:
            http.close()
            _serve.stop(p)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    phases: dict[str, dict] = {}
    for s in res.get("samples", []):
        ph = phases.setdefault(s["phase"], {"min": 0.0, "ticks": 0, "overruns": 0,
                                            "rate": [], "p99": []})  # fmt: skip
        ph["min"] += 5 / 60
        ph["ticks"] += s["ticks"]
        ph["overruns"] += s["overruns"]
        ph["rate"].append(s["rate_hz"])
        ph["p99"].append(s["tick_p99_ms"])
    res["phases"] = {
        k: {"minutes": round(v["min"], 1), "ticks": v["ticks"], "overruns": v["overruns"],
            "overrun_pct": round(100 * v["overruns"] / max(1, v["ticks"]), 1),
            "rate_hz_median": round(float(np.median(v["rate"])), 1),
            "rate_hz_min": round(float(np.min(v["rate"])), 1),
            "tick_p99_ms_max": round(float(np.max(v["p99"])), 1)}
        for k, v in phases.items()
    }  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1))
    summ = res.get("round", {}).get("summary") or {}
    print(f"decision: promoted {summ.get('promoted')} ({summ.get('why')})")
    if res.get("prevalidation"):
        pv = res["prevalidation"]
        print(f"prevalidation of the served model: {pv['status']}, done "
              f"{pv['minutes_after_start']} min after the server came up "
              f"(loop overruns meanwhile {pv['overrun_pct']} %)")  # fmt: skip
    print(f"round: {res.get('round', {}).get('status')}, request to end "
          f"{res.get('request_to_end_min')} min (goal <= 15), "
          f"{res.get('intervention_frames')} intervention frames")  # fmt: skip
    print("| phase | minutes | loop rate median / min [Hz] | tick p99 max [ms] | overruns |\n"
          "| --- | --- | --- | --- | --- |")  # fmt: skip
    for k, v in res["phases"].items():
        print(f"| {k} | {v['minutes']} | {v['rate_hz_median']} / {v['rate_hz_min']} "
              f"| {v['tick_p99_ms_max']} | {v['overruns']} ({v['overrun_pct']} %) |")  # fmt: skip


if __name__ == "__main__":
    main()
