"""Export to Parquet (pyarrow), readable by ``datasets.load_dataset("parquet", ...)``.

``frames.parquet`` columns (one row per frame):

| column | type | meaning |
| --- | --- | --- |
| episode_id, index | int64 | episode and control step (15 Hz) |
| route, agent, supervisor | string | from the episode |
| time | float64 | simulation time [s] |
| motion | list<float64> | motion state, ``sim.vocab.MOTION_FIELDS`` order |
| a_base, a_human, a_exec | list<float64> | [steer, throttle, brake]; a_human null without intervention |
| intervention | string | none / prompt / manual |
| prompt, instruction | string | prompt text (or null) and the current instruction |
| t_value, t_obstacle, t_path, t_state | float64 | trigger T and its terms |
| p_to, uncertainty | float64 | learned policy outputs (null without one) |
| model_version_id | int64 | model that ran (null for rule-based agents) |
| targets | list<float64> | route target points in the ego frame, (forward, right) pairs [m] |
| a_mobc | list<float64> | MOBC's own proposal before eq. 4 (null without MOBC) |
| img_left, img_middle, img_right | binary | JPEG bytes of the three views (null if not recorded) |

``episodes.parquet`` holds one row per episode (route, agent, supervisor, mode, seed,
**status** (running / finished / aborted / failed), budget, started_at, ended_at, ds, rc, is, failure,
infractions as JSON text). Only ``finished`` episodes are scored drives; an aborted episode's
frames are valid corrective pairs, and its ds/rc/is are null. Frames are streamed in chunks,
never all in memory; each frame row carries its episode's ``episode_status``.

**Only what is asked for.** ``tables`` picks the files (``episodes`` alone reads no frame),
and ``images=False`` leaves out the three JPEG columns (most of the bytes). :func:`fingerprint`
says whether an earlier export is still current.

**Atomic.** The files are written to temporary files in the output directory, fsynced, and
renamed over the old ones only when the whole export succeeded: a kill or a database error
mid-export leaves the previous export intact (and no partial file). Database errors become
:class:`ExportError` with one clear line.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import Engine, func, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from sim.vocab import VIEWS
from storage.engine import explain_db_error
from storage.files import fsync_path
from storage.frame import frame_columns
from storage.models import Episode, Frame


class ExportError(RuntimeError):
    """The export could not be completed (the previous files, if any, are untouched)."""


_ARROW = {"int": pa.int64(), "float": pa.float64(), "str": pa.string(), "bytes": pa.binary(),
          "vector": pa.list_(pa.float64())}  # fmt: skip
_EPISODE_FIELDS = [(c, pa.string()) for c in ("route", "agent", "supervisor", "station",
                                              "episode_status")]  # fmt: skip
_EPISODE_COLS = tuple(name for name, _ in _EPISODE_FIELDS)
_FRAME_FIELDS = [(c.name, _ARROW[c.kind]) for c in frame_columns()]

FRAME_SCHEMA = pa.schema([*_FRAME_FIELDS[:2], *_EPISODE_FIELDS, *_FRAME_FIELDS[2:]])
"""``frames.parquet``: the stored frame's fields (``storage.frame.FrameRow``, in order, the JPEG
views last in ``sim.vocab.VIEWS`` order), with the episode's columns after ``index``."""
IMAGE_COLS = tuple(f"img_{v}" for v in VIEWS)
TABLES = ("frames", "episodes")


def frame_schema(images: bool = True) -> pa.Schema:
    """:data:`FRAME_SCHEMA`, without the JPEG columns unless ``images``."""
    if images:
        return FRAME_SCHEMA
    return pa.schema([f for f in FRAME_SCHEMA if f.name not in IMAGE_COLS])


def fingerprint(engine: Engine) -> str:
    """A digest of what an export would contain: the frames' count and last id, and every
    episode's status and scores. Equal digests, equal exports (frames are append-only)."""
    with engine.connect() as c:
        frames = tuple(c.execute(select(func.count(Frame.id), func.max(Frame.id))).one())
        eps = [tuple(r) for r in c.execute(
            select(Episode.id, Episode.status, Episode.ds, Episode.rc, Episode.is_,
                   Episode.failure, Episode.ended_at).order_by(Episode.id)
        )]  # fmt: skip
    return hashlib.sha256(repr((frames, eps)).encode()).hexdigest()[:32]


def export_parquet(
    engine: Engine,
    out_dir: str | Path,
    chunk: int = 1000,
    tables: Iterable[str] = TABLES,
    images: bool = True,
) -> dict:
    """Write ``frames.parquet`` and/or ``episodes.parquet`` (``tables``) to ``out_dir``
    atomically; returns counts. Raises :class:`ExportError` (database) or ``OSError``
    (output directory)."""
    if not str(out_dir).strip():
        raise ExportError("the output directory is empty: give --out DIR")
    tables = tuple(tables)
    if not tables or set(tables) - set(TABLES):
        raise ExportError(f"tables must be some of {', '.join(TABLES)}, got {tables}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _remove_stale_tmps(out)
    tmps: list[Path] = []
    try:
        ep_tmp = _tmp(out, "episodes.parquet", tmps) if "episodes" in tables else None
        fr_tmp = _tmp(out, "frames.parquet", tmps) if "frames" in tables else None
        counts = _write(engine, ep_tmp, fr_tmp, chunk, images)
        for p in (ep_tmp, fr_tmp):
            if p is not None:
                fsync_path(p)
        # frames first: a reader that sees the new episodes file also sees the new frames.
        if fr_tmp is not None:
            os.replace(fr_tmp, out / "frames.parquet")
        if ep_tmp is not None:
            os.replace(ep_tmp, out / "episodes.parquet")
        fsync_path(out)
        return counts
    except SQLAlchemyError as e:
        raise ExportError(
            f"export failed, nothing written: {explain_db_error(e, engine.url)}"
        ) from None
    finally:
        for p in tmps:
            p.unlink(missing_ok=True)


def _remove_stale_tmps(out: Path) -> None:
    """Temporary files of killed exports (``.NAME.PID.*.tmp`` whose PID is gone)."""
    for p in out.glob(".*.parquet.*.tmp"):
        try:
            pid = int(p.name.split(".parquet.", 1)[1].split(".", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            p.unlink(missing_ok=True)
        except (ValueError, IndexError, PermissionError):
            continue


def _tmp(out: Path, name: str, tmps: list[Path]) -> Path:
    fd, path = tempfile.mkstemp(prefix=f".{name}.{os.getpid()}.", suffix=".tmp", dir=out)
    os.close(fd)
    os.chmod(path, 0o644)
    tmps.append(Path(path))
    return Path(path)


def _write(
    engine: Engine, ep_path: Path | None, fr_path: Path | None, chunk: int, images: bool
) -> dict:
    with Session(engine) as s:
        eps = list(s.scalars(select(Episode).order_by(Episode.id)))
        s.expunge_all()
    meta = {e.id: e for e in eps}
    ep_table = pa.table(
        {
            "episode_id": pa.array([e.id for e in eps], pa.int64()),
            "route": pa.array([e.route for e in eps], pa.string()),
            "agent": pa.array([e.agent for e in eps], pa.string()),
            "supervisor": pa.array([e.supervisor for e in eps], pa.string()),
            "station": pa.array([e.station for e in eps], pa.string()),
            "mode": pa.array([e.mode for e in eps], pa.string()),
            "seed": pa.array([e.seed for e in eps], pa.int64()),
            "status": pa.array([e.status for e in eps], pa.string()),
            "started_at": pa.array([e.started_at for e in eps], pa.timestamp("us", tz="UTC")),
            "ended_at": pa.array([e.ended_at for e in eps], pa.timestamp("us", tz="UTC")),
            "budget": pa.array([e.budget for e in eps], pa.int64()),
            "ds": pa.array([e.ds for e in eps], pa.float64()),
            "rc": pa.array([e.rc for e in eps], pa.float64()),
            "is": pa.array([e.is_ for e in eps], pa.float64()),
            "failure": pa.array([e.failure for e in eps], pa.string()),
            "infractions": pa.array([json.dumps(e.infractions or []) for e in eps], pa.string()),
        }
    )
    if ep_path is not None:
        pq.write_table(ep_table, ep_path)
    if fr_path is None:
        return {"episodes": len(eps), "frames": 0}
    n = 0
    schema = frame_schema(images)
    frame_cols = [k for k in schema.names if k not in _EPISODE_COLS]
    cols = [getattr(Frame, k) for k in frame_cols]
    with pq.ParquetWriter(fr_path, schema) as writer, engine.connect() as c:
        last_id = 0
        while True:
            rows = c.execute(
                select(Frame.id, *cols).where(Frame.id > last_id).order_by(Frame.id).limit(chunk)
            ).all()
            if not rows:
                break
            last_id = rows[-1][0]
            data: dict[str, list] = {k: [] for k in schema.names}
            for r in rows:
                rec = dict(zip(frame_cols, r[1:], strict=True))
                e = meta.get(rec["episode_id"])
                rec["route"] = e.route if e else None
                rec["agent"] = e.agent if e else None
                rec["supervisor"] = e.supervisor if e else None
                rec["station"] = e.station if e else None
                rec["episode_status"] = e.status if e else None
                for k in schema.names:
                    data[k].append(rec[k])
            writer.write_table(pa.table(data, schema=schema))
            n += len(rows)
    return {"episodes": len(eps), "frames": n}
