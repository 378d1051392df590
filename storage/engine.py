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

**URLs as users type them** (:func:`normalize_url`): a plain path (``data/x.db``) is a SQLite
file; ``postgresql://user@host/db`` uses psycopg 3 (SQLAlchemy 2.1's default driver, the one
the project depends on). A reading command opens with ``create=False`` and never creates a
database or its directory; a mistyped path is an error. Messages never show a password
(:func:`redact`).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar
from urllib.parse import unquote, urlsplit

from sqlalchemy import URL, Engine, create_engine, event, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import Session

DEFAULT_URL = "sqlite:///data/hilobc.db"
T = TypeVar("T")


class DatabaseError(RuntimeError):
    """A database that cannot be opened or used; the message says why (never a password)."""


def normalize_url(url: str) -> str:
    """``url`` as SQLAlchemy reads it: a plain path (no ``://``) is a SQLite file."""
    if not isinstance(url, str) or not url.strip():
        raise DatabaseError("the database URL is empty: give a path (data/x.db) or a URL")
    url = url.strip()
    if "://" not in url:
        return f"sqlite:///{url}"
    return url


def redact(url: str | URL) -> str:
    """``url`` with its password replaced by ``***`` (for messages and logs)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except (ArgumentError, ValueError, TypeError):
        return re.sub(r"(://[^:/@]*:)[^@]*@", r"\1***@", str(url))


def redact_text(msg: str, url: str | URL) -> str:
    """``msg`` with any occurrence of ``url``'s password replaced by ``***``."""
    try:
        pw = make_url(url).password
    except (ArgumentError, ValueError, TypeError):
        pw = None
    if pw:
        for form in {str(pw), unquote(str(pw))}:
            msg = msg.replace(form, "***")
    return re.sub(r"(://[^:/@\s]*:)[^@\s]*@", r"\1***@", msg)


def sqlite_path(url: str | URL) -> Path | None:
    """The file of a SQLite URL (``None`` for in-memory), also for the URI form
    ``sqlite:///file:PATH?mode=ro&uri=true``."""
    u = make_url(url)
    db = u.database or ""
    if db in ("", ":memory:"):
        return None
    if str(u.query.get("uri", "")).lower() in ("true", "1") and db.startswith("file:"):
        parts = urlsplit(db)
        if parts.query and "memory" in parts.query:
            return None
        return Path(unquote(parts.path)) if parts.path else None
    return Path(db)


def explain_db_error(e: BaseException, url: str | URL) -> str:
    """One clear, password-free line for a database error."""
    orig = getattr(e, "orig", None)
    msg = str(orig if orig is not None else e).strip().splitlines()[0] if str(e).strip() else ""
    low = msg.lower()
    where = redact(url)
    if "readonly" in low or "read-only" in low or "read only" in low:
        return f"database {where} is read-only ({msg})"
    if "disk" in low and "full" in low or "no space" in low:
        return f"the disk holding database {where} is full ({msg})"
    if "unable to open database" in low:
        return f"cannot open database {where}: {msg}"
    return redact_text(f"database {where}: {type(e).__name__}: {msg}", url)


def make_engine(url: str = DEFAULT_URL, echo: bool = False, create: bool = True) -> Engine:
    """An engine for ``url`` with the settings above (SQLite) or plain pooling (PostgreSQL).

    ``create=False`` (reading commands): a SQLite file that does not exist is a
    :class:`DatabaseError`, and no directory is made. Raises :class:`DatabaseError` for URLs
    that cannot be parsed or whose driver is missing."""
    url = normalize_url(url)
    try:
        u = make_url(url)
    except ArgumentError:
        raise DatabaseError(
            f"cannot read database URL {redact(url)!r}: give a path (data/x.db) or a URL "
            "such as sqlite:///data/x.db or postgresql://user@host:5432/dbname"
        ) from None
    if u.get_backend_name() == "sqlite":
        path = sqlite_path(u)
        if path is not None:
            if create:
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise DatabaseError(f"cannot create the directory of {path}: {e}") from None
            elif not path.is_file():
                raise DatabaseError(
                    f"database {path} does not exist (check the path; reading commands never "
                    "create a database)"
                )
        engine = create_engine(
            u, echo=echo, connect_args={"timeout": 5.0, "check_same_thread": False}
        )

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:
            # pysqlite's own transaction handling would defer BEGIN; we issue BEGIN ourselves.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            # busy_timeout first: switching a new file to WAL needs a lock another opener may hold.
            cur.execute("PRAGMA busy_timeout=5000")
            _set_wal(cur)
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _begin(conn) -> None:
            mode = conn.info.pop("begin_mode", "DEFERRED")
            conn.exec_driver_sql(f"BEGIN {mode}")

        return engine
    try:
        return create_engine(u, echo=echo, pool_pre_ping=True)
    except (NoSuchModuleError, ImportError) as e:
        raise DatabaseError(
            f"no driver for {redact(u)} ({e}); PostgreSQL URLs use psycopg 3: "
            "write postgresql://user@host:5432/dbname"
        ) from None


WAL_RETRY_S = 5.0
"""How long a connection retries switching a new SQLite file to WAL while other openers race."""


def _set_wal(cur) -> None:
    """``PRAGMA journal_mode=WAL``, retried: on a new file that other processes are opening at
    the same moment, SQLite can answer "database is locked" at once instead of calling the busy
    handler (it would deadlock waiting on a reader that waits on it; measured: 1 to 5 of 12
    simultaneous openers failed). Once the file is in WAL (persistent) this is a no-op."""
    import sqlite3

    deadline = time.monotonic() + WAL_RETRY_S
    delay = 0.005
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(delay)
            delay = min(0.1, delay * 2)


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
