"""Retention of camera views (issue "guard" 11): the live recorder writes about 0.7 GB an hour,
almost all of it the three JPEG views of each frame.

:func:`prune_views` clears the views (``img_left``, ``img_middle``, ``img_right`` set to NULL;
the frame row, its actions, labels and scores stay) of frames that no training set needs:

* only in episodes that ended more than ``keep_hours`` ago (a running episode is never touched);
* never in D_Init (the expert's unsupervised drives: pi_0's data);
* never within :data:`KEEP_CONTEXT` frames of an intervention frame or a relabelled span: every
  corrective pair keeps its views, and so do its input window, its lead-up (P_to's positives)
  and the margin after it;
* never while a training round is queued or running (it reads the frames it indexed);
* what remains are ordinary frames of supervised drives far from any takeover: P_to's
  negatives. :func:`storage.datasets.d_dep` leaves out a negative whose window reaches a
  cleared frame, so D_EH never refers to a frame without views.

On SQLite the file does not shrink: the freed pages are reused by new frames, so it stops
growing (``VACUUM`` returns them to the disk, offline). The live server runs this every
``retention_interval_s`` when ``HILOBC_RETENTION_HOURS`` is set; ``hilobc db prune-views``
runs it once (``--dry-run`` reports what it would clear).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import Engine, func, select, update

from sim.vocab import VIEWS
from storage.engine import write_transaction
from storage.models import Episode, Frame, Relabel, TrainingRound

KEEP_CONTEXT = 150
"""Frames kept with their views either side of an intervention or relabelled span (10 s at
15 Hz: more than a model window, the lead-up and the negative margin together)."""
MAX_WINDOW = 16
"""The longest input window (frames) a negative may need: ``d_dep`` drops a negative with a
cleared frame among its last ``MAX_WINDOW``."""
BATCH = 500
"""Frames cleared per write transaction (short transactions: the recorder writes meanwhile)."""
_VIEWS = tuple(f"img_{v}" for v in VIEWS)


@dataclass(frozen=True)
class PruneReport:
    """What :func:`prune_views` cleared (or, in a dry run, would clear)."""

    episodes: int
    """Episodes that lost views."""
    frames: int
    """Frames whose three views were cleared."""
    bytes: int
    """JPEG bytes cleared [B]."""
    skipped: str | None = None
    """Why nothing was pruned (a round in progress), or None."""


def _protected(indexes: list[int], spans: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Merged ``[a, b]`` index ranges kept with their views."""
    ranges = sorted([(i - KEEP_CONTEXT, i + KEEP_CONTEXT) for i in indexes]
                    + [(a - KEEP_CONTEXT, b + KEEP_CONTEXT) for a, b in spans])  # fmt: skip
    merged: list[tuple[int, int]] = []
    for a, b in ranges:
        if merged and a <= merged[-1][1] + 1:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


def prune_views(
    engine: Engine, keep_hours: float, now: datetime | None = None, dry_run: bool = False
) -> PruneReport:
    """Clear the views nothing needs (module docstring); ``keep_hours`` >= 0."""
    from storage.datasets import NEGATIVE_MARGIN

    if not keep_hours >= 0:
        raise ValueError("keep_hours must be >= 0")
    if KEEP_CONTEXT < NEGATIVE_MARGIN + MAX_WINDOW:  # the lead-ups' windows must keep views
        raise ValueError(f"KEEP_CONTEXT must be >= {NEGATIVE_MARGIN + MAX_WINDOW} frames")
    now = now or datetime.now(UTC)
    cutoff = now - timedelta(hours=keep_hours)
    with engine.connect() as c:
        busy = c.scalar(select(func.count(TrainingRound.id)).where(
            TrainingRound.status.in_(("queued", "running"))))  # fmt: skip
        if busy:
            return PruneReport(0, 0, 0, f"{busy} training round(s) queued or running")
        eps = c.execute(
            select(Episode.id).where(
                Episode.status != "running",
                Episode.ended_at.is_not(None),
                Episode.ended_at < cutoff,
                ~((Episode.agent == "expert") & Episode.supervisor.is_(None)),
            ).order_by(Episode.id)
        ).scalars().all()  # fmt: skip
    n_eps = n_frames = n_bytes = 0
    for ep in eps:
        with engine.connect() as c:
            iv = c.execute(select(Frame.index).where(
                Frame.episode_id == ep, Frame.intervention != "none")).scalars().all()  # fmt: skip
            spans = [tuple(r) for r in c.execute(
                select(Relabel.start, Relabel.end).where(Relabel.episode_id == ep))]  # fmt: skip
            keep = _protected(list(iv), spans)
            rows = c.execute(
                select(Frame.id, Frame.index,
                       func.coalesce(func.length(Frame.img_left), 0)
                       + func.coalesce(func.length(Frame.img_middle), 0)
                       + func.coalesce(func.length(Frame.img_right), 0))
                .where(Frame.episode_id == ep, Frame.img_left.is_not(None))
                .order_by(Frame.index)
            ).all()  # fmt: skip
        drop = [(fid, size) for fid, idx, size in rows
                if not any(a <= idx <= b for a, b in keep)]  # fmt: skip
        if not drop:
            continue
        n_eps += 1
        n_frames += len(drop)
        n_bytes += sum(int(s) for _, s in drop)
        if dry_run:
            continue
        ids = [fid for fid, _ in drop]
        for k in range(0, len(ids), BATCH):
            part = ids[k : k + BATCH]

            def clear(s, part: list[int] = part) -> None:
                s.execute(update(Frame).where(Frame.id.in_(part)).values(
                    dict.fromkeys(_VIEWS)))  # fmt: skip

            write_transaction(engine, clear)
    return PruneReport(n_eps, n_frames, n_bytes)


__all__ = ["KEEP_CONTEXT", "MAX_WINDOW", "PruneReport", "prune_views"]
