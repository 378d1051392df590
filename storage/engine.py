"""Database engines: SQLite by default (``data/hilobc.db``), PostgreSQL for labs, same code.

SQLite settings, per connection:

* ``journal_mode=WAL``: readers never block the writer, so an episode is readable while the
  frame writer appends to it, and the trainer reads while the server writes;
* ``synchronous=FULL``: corrective pairs are *labels* a human produced once and that cannot be
  regenerated, so a committed batch must survive power loss, not only a process crash. In WAL
  mode FULL costs one fsync per commit; the frame writer commits in batches, so that is a few
  fsyncs per second, well within budget (see bench/storage_speed.py);
* ``busy_timeout=5000`` ms and ``foreign_keys=ON``.

Transactions that read then write use ``BEGIN IMMEDIATE`` (:func:`write_transaction`), taking
the write lock up front so two writers cannot both read and then deadlock on upgrade; the whole
transaction is retried on ``database is locked``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

DEFAULT_URL = "sqlite:///data/hilobc.db"
T = TypeVar("T")


def make_engine(url: str = DEFAULT_URL, echo: bool = False) -> Engine:
    """An engine for ``url`` with the settings above (SQLite) or plain pooling (PostgreSQL)."""
    if url.startswith("sqlite"):
        path = url.split("///", 1)[1] if "///" in url else ""
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, echo=echo, connect_args={"timeout": 5.0, "check_same_thread": False}
        )

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001
            # pysqlite's own transaction handling would defer BEGIN; we issue BEGIN ourselves.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA busy_timeout=5000")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn) -> None:  # noqa: ANN001
            mode = conn.info.pop("begin_mode", "DEFERRED")
            conn.exec_driver_sql(f"BEGIN {mode}")

        return engine
    return create_engine(url, echo=echo, pool_pre_ping=True)


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def _is_busy(e: OperationalError) -> bool:
    msg = str(e.orig).lower() if e.orig is not None else str(e).lower()
    return "database is locked" in msg or "database is busy" in msg or "could not serialize" in msg


@contextmanager
def _session(engine: Engine, immediate: bool) -> Iterator[Session]:
    with engine.connect() as conn:
        if immediate and is_sqlite(engine):
            conn.info["begin_mode"] = "IMMEDIATE"
        with Session(bind=conn) as s, conn.begin():
            yield s


def write_transaction(
    engine: Engine, fn: Callable[[Session], T], retries: int = 20, backoff: float = 0.02
) -> T:
    """Run ``fn(session)`` in one read-then-write transaction (``BEGIN IMMEDIATE`` on SQLite),
    committing at the end; on a busy/locked database the whole transaction is retried."""
    delay = backoff
    for attempt in range(retries + 1):
        try:
            with _session(engine, immediate=True) as s:
                out = fn(s)
                s.flush()
            return out
        except OperationalError as e:
            if not _is_busy(e) or attempt == retries:
                raise
            time.sleep(delay)
            delay = min(delay * 2, 0.5)
    raise AssertionError("unreachable")


def read_session(engine: Engine) -> Session:
    """A session for reads (deferred transactions; WAL readers never block the writer)."""
    return Session(bind=engine)
