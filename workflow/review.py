"""Review of recorded episodes: replaying a frame as it was (views, HUD numbers, where the car
was) and relabelling a span as "should have intervened" with a corrective action or command
(pre-intervention relabelling, as in Sirius). The REST routes and the dashboard share these
services; the relabelled frames enter D_IA as type ``relabel`` (``storage.datasets``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sqlalchemy import Engine, func, select

from sim.vocab import VIEWS
from storage.engine import read_session, write_transaction
from storage.images import decode_jpeg
from storage.models import Episode, Frame, Relabel

MAX_SPAN = 15 * 60
"""Longest relabelled span [frames] (a minute at 15 Hz): a review marks moments, not drives."""


class ReviewError(ValueError):
    """A review request that cannot be carried out (the reason is for the reviewer)."""


class NotFound(ReviewError):
    """No such episode or frame."""


@dataclass(frozen=True)
class ReplayFrame:
    """One recorded frame as the dashboard shows it in replay."""

    episode_id: int
    index: int
    """Frame index in the episode."""
    frames: int
    """Frames the episode has."""
    time: float
    """Simulation time [s]."""
    speed: float
    """[m/s]."""
    x: float
    """[m]."""
    y: float
    """[m]."""
    heading: float
    """[rad]."""
    intervention: str
    """'none' | 'prompt' | 'manual' (what happened live)."""
    relabelled: bool
    """The frame lies in a reviewer's relabelled span."""
    instruction: str
    t_value: float
    p_to: float | None
    a_exec: tuple[float, float, float]
    a_human: tuple[float, float, float] | None
    views: tuple[np.ndarray, ...] | None
    """(left, middle, right) RGB uint8 (H, W, 3), or None (recorded without images)."""


def replay_frame(engine: Engine, episode_id: int, index: int) -> ReplayFrame:
    from sim.vocab import MOTION_FIELDS

    cols = (Frame.index, Frame.time, Frame.motion, Frame.intervention, Frame.instruction,
            Frame.t_value, Frame.p_to, Frame.a_exec, Frame.a_human,
            *(getattr(Frame, f"img_{v}") for v in VIEWS))  # fmt: skip
    with read_session(engine) as c:
        n = c.execute(
            select(func.count()).select_from(Frame).where(Frame.episode_id == episode_id)
        ).scalar_one()
        if n == 0:
            raise NotFound(f"episode {episode_id} has no recorded frames")
        r = c.execute(
            select(*cols).where(Frame.episode_id == episode_id, Frame.index == index)
        ).first()
        if r is None:
            raise NotFound(f"episode {episode_id} has no frame {index} (it has {n})")
        marked = c.execute(
            select(func.count())
            .select_from(Relabel)
            .where(Relabel.episode_id == episode_id, Relabel.start <= index, Relabel.end > index)
        ).scalar_one()
    m = dict(zip(MOTION_FIELDS, r[2], strict=False))
    imgs = r[9:]
    views = None
    if all(v is not None for v in imgs):
        views = tuple(decode_jpeg(bytes(v))[..., ::-1].copy() for v in imgs)  # BGR -> RGB
    return ReplayFrame(
        episode_id=episode_id, index=int(r[0]), frames=int(n), time=float(r[1]),
        speed=float(m["speed"]), x=float(m["x"]), y=float(m["y"]), heading=float(m["heading"]),
        intervention=r[3], relabelled=marked > 0, instruction=r[4] or "", t_value=float(r[5]),
        p_to=r[6], a_exec=tuple(r[7]), a_human=None if r[8] is None else tuple(r[8]),
        views=views,
    )  # fmt: skip


def relabel(
    engine: Engine,
    episode_id: int,
    start: int,
    end: int,
    reviewer: str,
    action: tuple[float, float, float] | None = None,
    command: str | None = None,
) -> dict:
    """Mark frames ``[start, end)`` of a recorded episode as "should have intervened", with the
    corrective ``action`` ([steer, throttle, brake]) and/or ``command`` (parser text). Returns
    the relabel's id and how many of its frames enter D_IA (those nobody corrected live)."""
    from workflow.control import parse_prompt

    reviewer = (reviewer or "").strip()
    if not reviewer:
        raise ReviewError("a reviewer name is required (it is stored with the relabel)")
    if action is None and not (command or "").strip():
        raise ReviewError("give the corrective action, the command, or both")
    if action is not None:
        from sim.world.control import Action

        Action(*(float(v) for v in action))  # ValueError names the bad channel
    if command is not None:
        command = command.strip()
        parse_prompt(command)  # UnknownCommand (a ValueError) lists what is understood
    if not (0 <= start < end):
        raise ReviewError(f"the span [{start}, {end}) is empty or negative")
    if end - start > MAX_SPAN:
        raise ReviewError(f"a span may hold at most {MAX_SPAN} frames, got {end - start}")

    def write(s):
        ep = s.get(Episode, episode_id)
        if ep is None:
            raise NotFound(f"no episode {episode_id}")
        n = s.execute(
            select(func.max(Frame.index)).where(Frame.episode_id == episode_id)
        ).scalar_one()
        if n is None or end > n + 1:
            raise ReviewError(
                f"episode {episode_id} has frames 0..{-1 if n is None else n}; "
                f"the span [{start}, {end}) runs past them"
            )
        uncorrected = s.execute(
            select(func.count()).select_from(Frame).where(
                Frame.episode_id == episode_id, Frame.index >= start, Frame.index < end,
                Frame.intervention == "none",
            )
        ).scalar_one()  # fmt: skip
        r = Relabel(episode_id=episode_id, start=start, end=end, reviewer=reviewer[:64],
                    action=None if action is None else [float(v) for v in action],
                    command=command or None)  # fmt: skip
        s.add(r)
        s.flush()
        return {"id": r.id, "episode_id": episode_id, "start": start, "end": end,
                "reviewer": r.reviewer, "frames": int(uncorrected)}  # fmt: skip

    return write_transaction(engine, write)


def relabels(engine: Engine, episode_id: int | None = None) -> list[dict]:
    q = select(Relabel).order_by(Relabel.id)
    if episode_id is not None:
        q = q.where(Relabel.episode_id == episode_id)
    with read_session(engine) as c:
        return [
            {"id": r.id, "episode_id": r.episode_id, "start": r.start, "end": r.end,
             "reviewer": r.reviewer, "action": r.action, "command": r.command,
             "created_at": r.created_at.isoformat() if r.created_at else None}
            for r in c.scalars(q)
        ]  # fmt: skip


def episode_track(engine: Engine, episode_id: int) -> list[tuple[int, float, float, str]]:
    """The ego's recorded path: (frame index, x [m], y [m], who drove: 'base' | 'mobc' |
    'human'), in frame order (the dashboard draws it coloured by driver)."""
    from sim.vocab import MOTION_FIELDS

    ix, iy = MOTION_FIELDS.index("x"), MOTION_FIELDS.index("y")
    with read_session(engine) as c:
        rows = c.execute(
            select(Frame.index, Frame.motion, Frame.intervention, Frame.p_to)
            .where(Frame.episode_id == episode_id)
            .order_by(Frame.index)
        ).all()
    return [
        (int(i), float(m[ix]), float(m[iy]),
         "human" if iv != "none" else ("mobc" if (p or 0.0) > 0.5 else "base"))
        for i, m, iv, p in rows
    ]  # fmt: skip


def recent_episodes(engine: Engine, limit: int = 20) -> list[dict]:
    """The latest episodes with their scores (newest first)."""
    with read_session(engine) as c:
        eps = c.scalars(select(Episode).order_by(Episode.id.desc()).limit(limit)).all()
        return [
            {"id": e.id, "route": e.route, "agent": e.agent, "station": e.station,
             "status": e.status, "mode": e.mode,
             "ds": e.ds, "rc": e.rc, "is": e.is_, "model_version_id": e.model_version_id}
            for e in eps
        ]  # fmt: skip
