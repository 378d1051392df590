"""Opening a database for use: create the schema on a new database, refuse unknown ones."""

from __future__ import annotations

from sqlalchemy import Engine

from storage.engine import make_engine
from storage.migrate import check, current_revision, upgrade


def open_database(url: str) -> Engine:
    """An engine for ``url``, migrated to head if it is new; raises
    :class:`storage.migrate.SchemaError` if it is at a revision this code does not know or
    behind (run ``hilobc db upgrade``)."""
    engine = make_engine(url)
    if current_revision(engine) is None:
        upgrade(engine)
    check(engine)
    return engine
