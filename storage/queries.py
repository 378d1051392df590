"""Queries over the log."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import Engine, text


@dataclass(frozen=True)
class Segment:
    """A contiguous run of intervention frames of one type."""

    episode_id: int
    kind: str
    """'prompt' or 'manual'."""
    start: int
    """First frame index."""
    end: int
    """Last frame index (inclusive)."""

    @property
    def frames(self) -> int:
        return self.end - self.start + 1


# Gaps and islands: within an episode and intervention type, consecutive frame indices share
# (index - row_number). Works on SQLite >= 3.25 and PostgreSQL.
_SEGMENTS = text(
    """
    SELECT episode_id, intervention, MIN("index") AS start, MAX("index") AS stop
    FROM (
        SELECT episode_id, intervention, "index",
               "index" - ROW_NUMBER() OVER (PARTITION BY episode_id, intervention ORDER BY "index") AS grp
        FROM frames
        WHERE intervention != 'none' AND (:episode_id IS NULL OR episode_id = :episode_id)
    ) AS runs
    GROUP BY episode_id, intervention, grp
    ORDER BY episode_id, start
    """
)


def intervention_segments(engine: Engine, episode_id: int | None = None) -> list[Segment]:
    """Intervention segments (start and end frames, type), optionally of one episode."""
    with engine.connect() as c:
        rows = c.execute(_SEGMENTS, {"episode_id": episode_id}).all()
    return [Segment(int(r[0]), str(r[1]), int(r[2]), int(r[3])) for r in rows]
