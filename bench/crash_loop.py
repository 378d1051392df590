"""Crash loop: SIGKILL a recording process at random points, many times, and count the damage.

Each round starts a child that records one episode the way ``hilobc collect`` does
(:class:`workflow.recording.EpisodeRecorder` over a :class:`storage.writer.FrameWriter`): it
submits frames (every 5th a corrective pair, all with three JPEG views) and, after each
``flush()``, prints how many frames are acknowledged, i.e. committed. The parent kills it with
SIGKILL at a uniformly random moment, then checks, on the same ever-growing database:

* **acknowledged frames lost**: frames the child reported as committed that are not in the
  database (goal 0);
* **integrity failures**: ``PRAGMA integrity_check`` not ``ok`` (goal 0; checked after every
  kill);
* that the next start's recovery pass marks the killed episode ``aborted``.

Bounded: ``--kills`` rounds (default 1000, about 10 minutes here). Prints a table and writes
JSON (default ``results/crash_loop.json``).

    python bench/crash_loop.py --kills 1000
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, time
import numpy as np
from storage.images import encode_jpeg
from storage.engine import make_engine
from storage.frame import FrameRow
from workflow.recording import EpisodeRecorder

engine = make_engine(sys.argv[1])
rec = EpisodeRecorder(engine)
ep = rec.begin(route="tiny-00", agent="weak", mode="headless", seed=0)
# A smooth synthetic view: about the size of a rendered one after JPEG.
yy, xx = np.mgrid[0:144, 0:256]
jpeg = encode_jpeg(np.dstack([xx % 256, yy * 1.7, (xx + yy) % 256]).astype(np.uint8))
print(f"episode {ep}", flush=True)
i = 0
while True:
    for _ in range(8):
        iv = i % 5 == 0
        rec.submit(FrameRow(
            episode_id=ep, index=i, time=i / 15.0, motion=tuple(float(k) for k in range(12)),
            a_base=(0.1, 0.5, 0.0), a_human=(-0.2, 0.0, 0.6) if iv else None,
            a_exec=(-0.2, 0.0, 0.6) if iv else (0.1, 0.5, 0.0),
            intervention="manual" if iv else "none", t_value=0.3,
            img_left=jpeg, img_middle=jpeg, img_right=jpeg,
        ))
        i += 1
    if rec.writer.flush(10):
        print(f"acked {i}", flush=True)
    time.sleep(0.02)  # ~400 frames/s: faster than a headless collect worker
"""


def one_kill(url: str, db: Path, rng: random.Random, k: int) -> dict:
    p = subprocess.Popen(
        [sys.executable, "-c", CHILD, url, str(k)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ep, acked = None, 0
    line = p.stdout.readline()
    if line.startswith("episode"):
        ep = int(line.split()[1])
    # Kill at a random moment within the first ~0.6 s of recording (mid-batch, mid-commit,
    # mid-checkpoint of the WAL: wherever it lands).
    t_kill = time.monotonic() + rng.uniform(0.0, 0.6)
    os.set_blocking(p.stdout.fileno(), False)
    buf = ""
    while time.monotonic() < t_kill and p.poll() is None:
        try:
            chunk = p.stdout.read()
        except (BlockingIOError, TypeError):
            chunk = None
        if chunk:
            buf += chunk
        time.sleep(0.005)
    p.send_signal(signal.SIGKILL)
    p.wait()
    try:
        rest = p.stdout.read()
    except (BlockingIOError, TypeError):
        rest = None
    buf += rest or ""
    for ln in buf.splitlines():
        if ln.startswith("acked"):
            acked = int(ln.split()[1])
    con = sqlite3.connect(db, timeout=30)
    try:
        stored = (
            con.execute("select count(*) from frames where episode_id = ?", (ep,)).fetchone()[0]
            if ep is not None
            else 0
        )
        integrity = con.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        con.close()
    return {"episode": ep, "acked": acked, "stored": stored, "integrity": integrity}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--per-db", type=int, default=250, help="kills per database file")
    ap.add_argument("--out", default="results/crash_loop.json")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from storage.engine import make_engine
    from storage.lifecycle import recover
    from storage.schema import open_database

    tmp = Path(tempfile.mkdtemp(prefix="hilobc-crash-"))
    rng = random.Random(args.seed)
    rows = []
    t0 = time.monotonic()
    from tqdm import tqdm

    statuses: dict[str, int] = {}
    left_running = {"episodes": 0, "rounds": 0}
    frames = 0
    size = 0
    # One database per --per-db kills (each grows to a few hundred MB of WAL-mode pages).
    for k in tqdm(range(args.kills), desc="kills", unit="kill"):
        db = tmp / f"crash{k // args.per_db}.db"
        url = f"sqlite:///{db}"
        if k % args.per_db == 0:
            open_database(url).dispose()
        rows.append(one_kill(url, db, rng, k))
        if (k + 1) % args.per_db == 0 or k + 1 == args.kills:
            rec = recover(make_engine(url))  # the next start's pass marks the killed episodes
            left_running = {n: left_running[n] + rec[n] for n in rec}
            con = sqlite3.connect(db)
            for st, n in con.execute("select status, count(*) from episodes group by status"):
                statuses[st] = statuses.get(st, 0) + n
            frames += con.execute("select count(*) from frames").fetchone()[0]
            con.close()
            size += db.stat().st_size
            for f in tmp.glob(f"{db.name}*"):
                f.unlink()
    wall = time.monotonic() - t0
    lost = sum(max(0, r["acked"] - r["stored"]) for r in rows)
    res = {
        "kills": len(rows),
        "wall_s": round(wall, 1),
        "acknowledged_frames": sum(r["acked"] for r in rows),
        "acknowledged_frames_lost": lost,
        "kills_with_loss": sum(1 for r in rows if r["acked"] > r["stored"]),
        "integrity_failures": sum(1 for r in rows if r["integrity"] != "ok"),
        "kills_before_first_ack": sum(1 for r in rows if r["acked"] == 0),
        "frames_in_db": frames,
        "databases": -(-len(rows) // args.per_db),
        "db_mb_total": round(size / 1e6, 1),
        "episode_status_after_recovery": statuses,
        "recovered_at_the_end": left_running,
    }
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"crash loop: {res['kills']} SIGKILLs of a recording process ({wall:.0f} s)")
    t.add_column("measure")
    t.add_column("value", justify="right")
    for k, v in res.items():
        t.add_row(k, json.dumps(v) if isinstance(v, dict) else str(v))
    Console(width=120).print(t)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
