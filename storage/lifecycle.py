"""Who owns a running episode or training round, and the recovery pass at the next start.

A row is ``running`` while a process records or trains it. That process writes its
:func:`owner_token` (``host:pid:start``) on the row and sets the final status in a ``finally``.
A process that dies without running its ``finally`` (SIGKILL, power loss) leaves the row
``running``; :func:`recover`, run whenever a database is opened for work
(:func:`storage.schema.open_database`), marks such episodes ``aborted`` and such rounds ``failed`` when their owner is gone.

The start time (clock ticks since boot, ``/proc/PID/stat`` field 22) makes the token immune to
pid reuse. Another host's process cannot be seen from here, so a running round or evaluation
also holds a **lease**: its owner writes ``heartbeat_at`` every :func:`beat_s`
(:func:`heartbeat`), and one whose heartbeat is older than :func:`lease_s` is failed by any
process's :func:`recover` (the trainer in another container or on another machine was killed).
"""

from __future__ import annotations

import os
import socket
from datetime import UTC, datetime, timedelta

from sqlalchemy import ColumnElement, Engine, and_, case, func, literal, or_, select, update
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from storage.engine import write_transaction
from storage.models import Episode, Evaluation, TrainingRound

RECOVERED = "its process ended without finishing (marked aborted at the next start)"
LEASE_LOST = (
    "its trainer stopped beating (killed, crashed or cut off: no heartbeat for longer than the "
    "lease); its candidate, if any, was never promoted"
)
RECOVERED_ROUND = (
    "its process ended mid-round (killed or crashed); its candidate, if any, was never promoted"
)
RECOVERED_EVALUATION = "its process ended mid-run (killed or crashed); no score was stored"
_RECOVERED_BEFORE = (
    "its process ended mid-round (killed or crashed; marked failed at the next start); "
    "its candidate, if any, was never promoted"
)  # the wording of sessions before 28, for rounds and evaluations alike: still in databases
STOPPED_MIDWAY = (RECOVERED_ROUND, RECOVERED_EVALUATION, LEASE_LOST, _RECOVERED_BEFORE)
"""The errors of a job that did not fail by itself but was cut off (a rerun may succeed)."""


LEASE_S = 30.0
"""A running round or evaluation whose heartbeat is older than this [s] is failed by any
process's :func:`recover` (``HILOBC_LEASE_S`` overrides it: :func:`lease_s`)."""


def _priority(table: type) -> ColumnElement:
    """0 for a round a user requested, 1 for an automatic one (a trigger's): the queue's first
    key. Evaluations have no trigger: all 1."""
    if table is TrainingRound:
        return case((TrainingRound.trigger == "request", 0), else_=1)
    return literal(1)


def queue_order(table: type) -> tuple[ColumnElement, ...]:
    """The order queued rows of ``table`` are claimed in: requested rounds before automatic
    ones, then the oldest first."""
    return (_priority(table), table.id)


def queue_position(s: Session, table: type, row: object) -> int:
    """Where a queued row stands: 1 is claimed next."""
    pri = 0 if getattr(row, "trigger", None) == "request" else 1
    p = _priority(table)
    ahead = s.scalar(select(func.count()).select_from(table).where(
        table.status == "queued",
        or_(p < pri, and_(p == pri, table.id < row.id))))  # fmt: skip
    return int(ahead or 0) + 1


def lease_s() -> float:
    """The lease [s]: ``HILOBC_LEASE_S`` if set (tests shorten it), else :data:`LEASE_S`."""
    return float(os.environ.get("HILOBC_LEASE_S") or LEASE_S)


def beat_s() -> float:
    """How often the owner of a running round or evaluation writes its heartbeat [s]."""
    return lease_s() / 6


def heartbeat(engine: Engine, table: type, row_id: int) -> None:
    """The owner's heartbeat on its running row (one short write; see the module docstring)."""

    def beat(s):
        s.execute(update(table).where(table.id == row_id, table.status == "running")
                  .values(heartbeat_at=datetime.now(UTC)))  # fmt: skip

    write_transaction(engine, beat)


def lease_expired(heartbeat_at: datetime | None, now: datetime | None = None) -> bool:
    """Whether a row's lease has run out (never for a row that never beat)."""
    if heartbeat_at is None:
        return False
    if heartbeat_at.tzinfo is None:  # SQLite hands back naive UTC
        heartbeat_at = heartbeat_at.replace(tzinfo=UTC)
    return (now or datetime.now(UTC)) - heartbeat_at > timedelta(seconds=lease_s())


def _start_ticks(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
    except OSError:
        return None
    # The command name (field 2) may hold spaces and parentheses: split after its last ')'.
    return stat.rsplit(")", 1)[1].split()[19]


def owner_token(pid: int | None = None) -> str:
    """``host:pid:start`` of this process (or of ``pid``)."""
    pid = os.getpid() if pid is None else pid
    return f"{socket.gethostname()}:{pid}:{_start_ticks(pid) or '?'}"


def owner_alive(token: str | None) -> bool:
    """Whether the process named by ``token`` still runs (True when it cannot be told)."""
    if not token:
        return False
    try:
        host, pid_s, start = token.rsplit(":", 2)
        pid = int(pid_s)
    except ValueError:
        return False
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    return start == "?" or _start_ticks(pid) == start


def recover(engine: Engine) -> dict[str, int]:
    """Mark ``running`` episodes whose owner is gone ``aborted`` (their committed frames are
    kept) and such rounds ``failed`` (a round that died did not do its work; nothing it made
    was served); returns the counts. A database that cannot be written (read-only) is left as
    it is."""

    def fix(s):
        now = datetime.now(UTC)
        n_ep = n_rd = 0
        for e in s.scalars(select(Episode).where(Episode.status == "running")):
            if not owner_alive(e.owner):
                e.status, e.ended_at = "aborted", now
                n_ep += 1
        for table in (TrainingRound, Evaluation):
            for r in s.scalars(select(table).where(table.status == "running")):
                if not owner_alive(r.owner):
                    why = RECOVERED_ROUND if table is TrainingRound else RECOVERED_EVALUATION
                    r.status, r.finished_at, r.error = "failed", now, why
                    n_rd += 1
                elif lease_expired(r.heartbeat_at, now):
                    r.status, r.finished_at, r.error = "failed", now, LEASE_LOST
                    n_rd += 1
        return {"episodes": n_ep, "rounds": n_rd}

    with engine.connect() as c:
        stale = [(r[0], None) for r in c.execute(
            select(Episode.owner).where(Episode.status == "running").limit(1000)).all()]  # fmt: skip
        for table in (TrainingRound, Evaluation):
            stale += c.execute(select(table.owner, table.heartbeat_at)
                               .where(table.status == "running").limit(1000)).all()  # fmt: skip
    if all(owner_alive(o) and not lease_expired(h) for o, h in stale):
        return {"episodes": 0, "rounds": 0}  # nothing to write: no write lock taken
    try:
        return write_transaction(engine, fix)
    except SQLAlchemyError:
        return {"episodes": 0, "rounds": 0}


def check_integrity(engine: Engine) -> None:
    """Refuse a damaged database with one clear line (:class:`storage.engine.DatabaseError`):
    SQLite's ``PRAGMA quick_check`` (seconds on a large file, so the server runs it once at
    start, not every command). PostgreSQL guards its own pages; nothing to do there."""
    from storage.engine import DatabaseError, is_sqlite, redact

    if not is_sqlite(engine):
        return
    try:
        with engine.connect() as c:
            rows = [r[0] for r in c.exec_driver_sql("PRAGMA quick_check").fetchall()]
    except SQLAlchemyError as e:  # "database disk image is malformed" before any row
        rows = [str(getattr(e, "orig", e))]
    if rows != ["ok"]:
        path = engine.url.database
        raise DatabaseError(
            f"database {redact(engine.url)} is damaged ({len(rows)} problem(s), first: "
            f"{rows[0][:160]}); restore a backup, or salvage it with `sqlite3 {path} .recover`"
        )
