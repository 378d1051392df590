"""Storage speed: sustained FrameWriter throughput with 3 JPEG views, dataset read throughput
(0 and 2 DataLoader workers), and database size per hour of live driving.

Frames carry real rendered camera views (a world is driven to produce them) encoded at the
default JPEG quality. Prints a table and writes results/storage_speed.json.

Run: .venv/bin/python bench/storage_speed.py [--frames 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from sqlalchemy import func, select
from torch.utils.data import DataLoader

from sim.agents import make_agent
from sim.world.core import World, observe
from storage.datasets import SampleRef
from storage.engine import make_engine, write_transaction
from storage.frame import FrameRow
from storage.images import encode_jpeg
from storage.migrate import upgrade
from storage.models import Episode, Frame
from storage.writer import FrameWriter
from trainer.dataset import FrameWindowDataset


def _views(n: int) -> list[tuple[bytes, bytes, bytes]]:
    """JPEG views of n/10 distinct rendered frames (reused cyclically)."""
    w = World("short-02")
    ag = make_agent("expert")
    ag.reset(w.route)
    out = []
    for _ in range(max(1, n // 10)):
        o = observe(w, cameras=True, privileged=True)
        out.append(tuple(encode_jpeg(v) for v in o.cameras.views()))
        w.step(ag.act(o))
        if w.done:
            w.reset()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--out", default="results/storage_speed.json")
    ap.add_argument("--url", default=None, help="database URL (default: a temporary SQLite file)")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp()
    url = args.url or f"sqlite:///{tmp}/bench.db"
    engine = make_engine(url)
    upgrade(engine)
    views = _views(args.frames)

    def add(s):
        e = Episode(route="short-02", agent="expert", mode="headless")
        s.add(e)
        s.flush()
        return e.id

    ep = write_transaction(engine, add)
    rows = [
        FrameRow(
            episode_id=ep,
            index=i,
            time=i / 15,
            motion=tuple(float(k) for k in range(12)),
            a_base=(0.0, 0.5, 0.0),
            a_human=(0.1, 0.0, 0.6) if i % 5 == 0 else None,
            a_exec=(0.1, 0.0, 0.6) if i % 5 == 0 else (0.0, 0.5, 0.0),
            intervention="manual" if i % 5 == 0 else "none",
            t_value=0.2,
            img_left=views[i % len(views)][0],
            img_middle=views[i % len(views)][1],
            img_right=views[i % len(views)][2],
        )
        for i in range(args.frames)
    ]
    w = FrameWriter(engine, max_queue=args.frames + 1)
    t = time.perf_counter()
    for r in rows:
        w.submit(r)
    w.close(timeout=600)
    write_s = time.perf_counter() - t
    write_fps = args.frames / write_s
    with engine.connect() as c:
        n = c.execute(select(func.count()).select_from(Frame)).scalar_one()
    assert n == args.frames, (n, args.frames)
    jpeg_bytes = sum(len(v[0]) + len(v[1]) + len(v[2]) for v in views) / len(views)
    size = os.path.getsize(url.split("///", 1)[1]) if url.startswith("sqlite") else None
    if size is not None:
        wal = url.split("///", 1)[1] + "-wal"
        size += os.path.getsize(wal) if os.path.exists(wal) else 0
    per_frame = size / args.frames if size else None
    per_hour_gb = per_frame * 15 * 3600 / 1e9 if per_frame else None
    refs = [SampleRef(0, ep, i) for i in range(0, args.frames)]
    read = {}
    for workers in (0, 2):
        ds = FrameWindowDataset(url, refs[: min(len(refs), 1200)], window=4)
        t = time.perf_counter()
        k = 0
        for batch in DataLoader(ds, batch_size=32, num_workers=workers):
            k += batch["images"].shape[0]
        read[workers] = k / (time.perf_counter() - t)
    res = {
        "bench": "storage_speed",
        "url": url.split("://")[0],
        "frames": args.frames,
        "write_frames_per_s": round(write_fps, 1),
        "jpeg_bytes_per_frame_3_views": round(jpeg_bytes),
        "db_bytes_per_frame": round(per_frame) if per_frame else None,
        "db_gb_per_hour_at_15hz": round(per_hour_gb, 2) if per_hour_gb else None,
        "read_samples_per_s_window4": {f"workers_{k}": round(v, 1) for k, v in read.items()},
    }
    print(f"{'write frames/s (3 JPEG views)':<36} {res['write_frames_per_s']:>10}")
    print(f"{'JPEG bytes per frame (3 views)':<36} {res['jpeg_bytes_per_frame_3_views']:>10}")
    print(f"{'DB bytes per frame':<36} {res['db_bytes_per_frame']!s:>10}")
    print(f"{'DB GB per hour of live driving':<36} {res['db_gb_per_hour_at_15hz']!s:>10}")
    for k, v in res["read_samples_per_s_window4"].items():
        print(f"{'dataset samples/s (window 4), ' + k:<36} {v:>10}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
