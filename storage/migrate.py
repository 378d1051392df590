"""Alembic migrations, run programmatically: ``hilobc db upgrade`` and the startup check.

Startup refuses a database whose revision this code does not know (a newer schema written by a
newer version, or a foreign database), with a message that says what to do, rather than reading
or writing it.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

MIGRATIONS = Path(__file__).parent / "migrations"


class SchemaError(RuntimeError):
    """The database's schema revision is unknown or behind this code."""


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def head_revision() -> str:
    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()  # type: ignore[return-value]


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


MIGRATION_LOCK = 0x48494C4F  # "HILO": the PostgreSQL advisory lock key of schema changes


def upgrade(engine: Engine, revision: str = "head") -> str:
    """Upgrade the database to ``revision`` (default: the latest); returns the new revision.

    The write lock is taken *before* Alembic reads the current revision (``BEGIN IMMEDIATE`` on
    SQLite, a transaction-scoped advisory lock on PostgreSQL): two processes opening a new
    database at once then run the migration one after the other, and the second finds the
    schema at head and does nothing."""
    cfg = alembic_config(engine.url.render_as_string(hide_password=False))
    with engine.connect() as conn:
        if conn.dialect.name == "sqlite":
            conn.info["begin_mode"] = "IMMEDIATE"
        with conn.begin():
            if conn.dialect.name == "postgresql":
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK})")
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, revision)
    return current_revision(engine) or ""


def check(engine: Engine) -> None:
    """Raise :class:`SchemaError` unless the database is at this code's head revision."""
    cur = current_revision(engine)
    head = head_revision()
    if cur == head:
        return
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    known = {r.revision for r in script.walk_revisions()}
    url = engine.url.render_as_string(hide_password=True)
    if cur is None:
        raise SchemaError(
            f"database {url} has no HiL-OBC schema; run `hilobc db upgrade --db {url}`"
        )
    if cur not in known:
        raise SchemaError(
            f"database {url} is at unknown revision {cur!r} (this code knows up to {head!r}); "
            "it was written by a newer or different version of HiL-OBC Lab: upgrade the code, "
            "or point --db at another database"
        )
    raise SchemaError(
        f"database {url} is at revision {cur!r}, behind {head!r}; run `hilobc db upgrade --db {url}`"
    )
