"""Reading the recorded data for the faces: episodes with their frames and supervision events,
one camera view of one frame, and the newest rows (or one row) of a table as the API returns
them. The REST routes call these; no route holds SQL."""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import Engine, func, select

from storage.engine import read_session
from storage.models import Episode, Frame, SupervisionEvent

EPISODE_FIELDS = ("id", "route", "agent", "supervisor", "station", "mode", "status", "seed",
                  "model_version_id", "ds", "rc", "failure")  # fmt: skip
"""An episode's columns as listed (``is`` and ``started_at`` are added)."""
FRAME_FIELDS = (Frame.index, Frame.time, Frame.intervention, Frame.prompt, Frame.instruction,
                Frame.a_base, Frame.a_human, Frame.a_exec, Frame.a_mobc, Frame.p_to,
                Frame.t_value, Frame.model_version_id, Frame.motion)  # fmt: skip
"""A frame's columns as an episode returns them (the views are fetched one at a time)."""
EVENT_FIELDS = ("frame", "time", "event", "src", "dst", "detail")


class NotFound(LookupError):
    """No such episode, frame or row; the message says which."""


def reason(e: BaseException) -> str:
    """An error's message as a person reads it: a ``KeyError``'s own text, not its repr (whose
    quotes stripping would also take a quote that ends the message)."""
    if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        return e.args[0]
    return str(e)


class NothingToCancel(RuntimeError):
    """The round or evaluation is finished, failed or cancelled already."""


def list_episodes(engine: Engine, limit: int, offset: int) -> dict:
    """``{"total", "episodes"}``: the newest first."""
    with read_session(engine) as c:
        total = c.execute(select(func.count()).select_from(Episode)).scalar_one()
        rows = c.scalars(select(Episode).order_by(Episode.id.desc()).limit(limit)
                         .offset(offset)).all()  # fmt: skip
    return {"total": total, "episodes": [
        {**{k: getattr(r, k) for k in EPISODE_FIELDS}, "is": r.is_,
         "started_at": r.started_at.isoformat() if r.started_at else None} for r in rows]}  # fmt: skip


def episode_detail(engine: Engine, episode_id: int, limit: int, offset: int) -> dict:
    """The episode, ``frames_total``, ``limit`` of its frames from ``offset``, and every
    supervision event."""
    with read_session(engine) as c:
        ep = c.get(Episode, episode_id)
        if ep is None:
            raise NotFound(f"no episode {episode_id}")
        n = c.execute(select(func.count()).select_from(Frame)
                      .where(Frame.episode_id == episode_id)).scalar_one()  # fmt: skip
        frames = c.execute(select(*FRAME_FIELDS).where(Frame.episode_id == episode_id)
                           .order_by(Frame.index).limit(limit).offset(offset)).all()  # fmt: skip
        events = c.scalars(select(SupervisionEvent).where(
            SupervisionEvent.episode_id == episode_id).order_by(SupervisionEvent.id)).all()  # fmt: skip
    out = {k: getattr(ep, k) for k in (*EPISODE_FIELDS, "infractions")}
    out["is"] = ep.is_
    out["frames_total"] = n
    out["frames"] = [dict(f._mapping) for f in frames]
    out["events"] = [{k: getattr(e, k) for k in EVENT_FIELDS} for e in events]
    return out


def frame_jpeg(engine: Engine, episode_id: int, index: int, view: str) -> bytes:
    """One stored camera view (``sim.vocab.VIEWS``) of one frame, as JPEG bytes."""
    col = getattr(Frame, f"img_{view}")
    with engine.connect() as c:
        row = c.execute(
            select(col).where(Frame.episode_id == episode_id, Frame.index == index)
        ).first()
    if row is None:
        raise NotFound(f"no frame {index} in episode {episode_id}")
    if row[0] is None:
        raise NotFound(f"frame {index} of episode {episode_id} has no {view} view")
    return bytes(row[0])


def latest_rows(
    engine: Engine, table: type, out: Callable[[object], dict], limit: int
) -> list[dict]:
    """The newest ``limit`` rows of ``table``, each through ``out``."""
    with read_session(engine) as c:
        return [out(r) for r in c.scalars(select(table).order_by(table.id.desc()).limit(limit))]


def one_row(
    engine: Engine, table: type, out: Callable[[object], dict], row_id: int, what: str
) -> dict:
    """Row ``row_id`` of ``table`` through ``out``; :class:`NotFound` names it as ``what``."""
    with read_session(engine) as c:
        r = c.get(table, row_id)
        if r is None:
            raise NotFound(f"no {what} {row_id}")
        return out(r)
