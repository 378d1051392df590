"""Opening a database for use: create the schema on a new database, refuse unknown ones, and
run the recovery pass (:func:`storage.lifecycle.recover`)."""

from __future__ import annotations

from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError

from storage.engine import DatabaseError, explain_db_error, make_engine, redact
from storage.lifecycle import recover
from storage.migrate import SchemaError, check, current_revision, upgrade


def open_database(url: str, create: bool = True, recover_stale: bool = True) -> Engine:
    """An engine for ``url``, migrated to head if it is new; raises
    :class:`storage.migrate.SchemaError` if it is at a revision this code does not know or
    behind (run ``hilobc db upgrade``), and :class:`storage.engine.DatabaseError` (one clear
    line) if it cannot be reached.

    ``create=False`` is for reading commands: a database (file or schema) that does not exist
    is an error, never created. ``recover_stale=False`` leaves the recovery pass
    (:func:`storage.lifecycle.recover`) to the caller, which then knows what it recovered."""
    engine = make_engine(url, create=create)
    try:
        if current_revision(engine) is None:
            if not create:
                raise SchemaError(
                    f"database {redact(engine.url)} has no HiL-OBC schema (is it the right one?)"
                )
            upgrade(engine)
        check(engine)
        if recover_stale:
            recover(engine)
    except SQLAlchemyError as e:
        engine.dispose()
        raise DatabaseError(explain_db_error(e, engine.url)) from None
    except BaseException:
        engine.dispose()
        raise
    return engine
