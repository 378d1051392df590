"""Export to Parquet (pyarrow), readable by ``datasets.load_dataset("parquet", ...)``.

``frames.parquet`` columns (one row per frame):

| column | type | meaning |
| --- | --- | --- |
| episode_id, index | int64 | episode and control step (15 Hz) |
| route, agent, supervisor | string | from the episode |
| time | float64 | simulation time [s] |
| motion | list<float64> | motion state, ``sim.world.MOTION_FIELDS`` order |
| a_base, a_human, a_exec | list<float64> | [steer, throttle, brake]; a_human null without intervention |
| intervention | string | none / prompt / manual |
| prompt, instruction | string | prompt text (or null) and the current instruction |
| t_value, t_obstacle, t_path, t_state | float64 | trigger T and its terms |
| p_to, uncertainty | float64 | learned policy outputs (null without one) |
| model_version_id | int64 | model that ran (null for rule-based agents) |
| img_left, img_middle, img_right | binary | JPEG bytes of the three views (null if not recorded) |

``episodes.parquet`` holds one row per episode (route, agent, supervisor, mode, seed, ds, rc,
is, failure, infractions as JSON text). Frames are streamed in chunks, never all in memory.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from storage.models import Episode, Frame

FRAME_SCHEMA = pa.schema(
    [
        ("episode_id", pa.int64()),
        ("index", pa.int64()),
        ("route", pa.string()),
        ("agent", pa.string()),
        ("supervisor", pa.string()),
        ("time", pa.float64()),
        ("motion", pa.list_(pa.float64())),
        ("a_base", pa.list_(pa.float64())),
        ("a_human", pa.list_(pa.float64())),
        ("a_exec", pa.list_(pa.float64())),
        ("intervention", pa.string()),
        ("prompt", pa.string()),
        ("instruction", pa.string()),
        ("t_value", pa.float64()),
        ("t_obstacle", pa.float64()),
        ("t_path", pa.float64()),
        ("t_state", pa.float64()),
        ("p_to", pa.float64()),
        ("uncertainty", pa.float64()),
        ("model_version_id", pa.int64()),
        ("img_left", pa.binary()),
        ("img_middle", pa.binary()),
        ("img_right", pa.binary()),
    ]
)
_FRAME_COLS = [f.name for f in FRAME_SCHEMA if f.name not in ("route", "agent", "supervisor")]


def export_parquet(engine: Engine, out_dir: str | Path, chunk: int = 1000) -> dict:
    """Write ``frames.parquet`` and ``episodes.parquet`` to ``out_dir``; returns counts."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with Session(engine) as s:
        eps = list(s.scalars(select(Episode).order_by(Episode.id)))
        s.expunge_all()
    meta = {e.id: e for e in eps}
    ep_table = pa.table(
        {
            "episode_id": [e.id for e in eps],
            "route": [e.route for e in eps],
            "agent": [e.agent for e in eps],
            "supervisor": [e.supervisor for e in eps],
            "mode": [e.mode for e in eps],
            "seed": [e.seed for e in eps],
            "ds": [e.ds for e in eps],
            "rc": [e.rc for e in eps],
            "is": [e.is_ for e in eps],
            "failure": [e.failure for e in eps],
            "infractions": [json.dumps(e.infractions or []) for e in eps],
        }
    )
    pq.write_table(ep_table, out / "episodes.parquet")
    n = 0
    cols = [getattr(Frame, k) for k in _FRAME_COLS]
    with pq.ParquetWriter(out / "frames.parquet", FRAME_SCHEMA) as writer, engine.connect() as c:
        last_id = 0
        while True:
            rows = c.execute(
                select(Frame.id, *cols).where(Frame.id > last_id).order_by(Frame.id).limit(chunk)
            ).all()
            if not rows:
                break
            last_id = rows[-1][0]
            data: dict[str, list] = {k: [] for k in FRAME_SCHEMA.names}
            for r in rows:
                rec = dict(zip(_FRAME_COLS, r[1:], strict=True))
                e = meta.get(rec["episode_id"])
                rec["route"] = e.route if e else None
                rec["agent"] = e.agent if e else None
                rec["supervisor"] = e.supervisor if e else None
                for k in FRAME_SCHEMA.names:
                    data[k].append(rec[k])
            writer.write_table(pa.table(data, schema=FRAME_SCHEMA))
            n += len(rows)
    return {"episodes": len(eps), "frames": n}
