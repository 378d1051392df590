"""Opening databases as users type them: races on a new file, paths that must not be created,
URL forms, drivers, and passwords kept out of messages."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from storage.engine import DatabaseError, make_engine, normalize_url, redact, redact_text
from storage.migrate import SchemaError, head_revision
from storage.schema import open_database
from tests.reaper import spawn
from tests.storage.conftest import PG_URL

ROOT = Path(__file__).resolve().parents[2]

_OPENER = """
import os, sys, time
from pathlib import Path
from storage.schema import open_database  # imported before the barrier: only opening races

url, barrier, me, n = sys.argv[1], Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
(barrier / me).touch()  # here, ready
while len(list(barrier.iterdir())) < n:  # until every process is
    time.sleep(0.0005)
existed = os.path.exists(url.removeprefix("sqlite:///"))
open_database(url)
print("existed" if existed else "created")
"""
N_OPENERS = 12


@pytest.mark.process
def test_processes_opening_a_new_database_at_once_all_succeed(tmp_path):
    """Twelve processes that have all imported storage wait at a file barrier, then open a
    database that does not exist yet; every one succeeds and the schema is at head. The race
    is real: more than one of them found no database file when it went to open it."""
    from storage.migrate import current_revision

    for attempt in range(3):
        db = tmp_path / f"race{attempt}.db"
        barrier = tmp_path / f"barrier{attempt}"
        barrier.mkdir()
        procs = [
            spawn(
                [
                    sys.executable,
                    "-c",
                    _OPENER,
                    f"sqlite:///{db}",
                    str(barrier),
                    str(i),
                    str(N_OPENERS),
                ],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )  # fmt: skip
            for i in range(N_OPENERS)
        ]
        results = [p.communicate(timeout=120) for p in procs]
        failed = [err for (out, err), p in zip(results, procs, strict=True) if p.returncode]
        assert not failed, (
            f"attempt {attempt}: {len(failed)} of {N_OPENERS} failed: {failed[0][-500:]}"
        )
        saw = [out.strip() for out, _ in results]
        assert saw.count("created") >= 2, f"attempt {attempt}: no race happened: {saw}"
        engine = make_engine(f"sqlite:///{db}", create=False)
        assert current_revision(engine) == head_revision()
        engine.dispose()


def test_switching_a_new_file_to_wal_waits_for_a_writer_that_holds_it(tmp_path):
    """The race the barrier test found (1 to 5 of 12 openers failed, "database is locked"): a
    file still in rollback mode whose write lock another connection holds makes SQLite refuse
    ``journal_mode=WAL`` at once, without the busy handler. The opener retries until it is
    released, and the file ends in WAL."""
    import sqlite3
    import threading
    import time

    db = tmp_path / "new.db"
    holder = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
    holder.execute("create table t (i integer)")
    holder.execute("BEGIN IMMEDIATE")  # RESERVED, rollback journal
    threading.Timer(0.3, lambda: holder.execute("COMMIT")).start()
    t0 = time.monotonic()
    engine = make_engine(f"sqlite:///{db}")
    with engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    assert time.monotonic() - t0 >= 0.25  # it waited for the holder, it did not skip WAL
    engine.dispose()
    holder.close()


def test_reading_never_creates_a_database(tmp_path):
    missing = tmp_path / "no" / "such" / "dir" / "x.db"
    with pytest.raises(DatabaseError, match="does not exist"):
        open_database(f"sqlite:///{missing}", create=False)
    assert not (tmp_path / "no").exists()
    empty = tmp_path / "empty.db"
    empty.touch()
    with pytest.raises(SchemaError, match="no HiL-OBC schema"):
        open_database(str(empty), create=False)


def test_uri_form_makes_no_stray_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    open_database(str(tmp_path / "real.db")).dispose()
    e = open_database(f"sqlite:///file:{tmp_path / 'real.db'}?mode=ro&uri=true", create=False)
    e.dispose()
    with pytest.raises(DatabaseError, match="does not exist"):
        make_engine("sqlite:///file:sub/none.db?mode=ro&uri=true", create=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["real.db", "real.db-shm", "real.db-wal"]


def test_a_plain_path_is_sqlite(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert normalize_url("data/x.db") == "sqlite:///data/x.db"
    open_database("data/x.db").dispose()
    assert (tmp_path / "data" / "x.db").is_file()
    with pytest.raises(DatabaseError, match="empty"):
        normalize_url("  ")


def test_passwords_are_redacted():
    url = "postgresql://lab:s3cr%40t@db.example:5432/hilobc"
    assert "s3cr" not in redact(url) and "***" in redact(url)
    msg = redact_text("connection to postgresql://lab:s3cr%40t@db.example failed for s3cr@t", url)
    assert "s3cr" not in msg
    with pytest.raises(DatabaseError) as e:
        open_database("postgresql://lab:s3cret@127.0.0.1:1/none")
    assert "s3cret" not in str(e.value) and "127.0.0.1" in str(e.value)


def test_a_missing_driver_is_one_clear_message():
    with pytest.raises(DatabaseError, match="psycopg 3"):
        make_engine("postgresql+pg8000://u@127.0.0.1/x")


@pytest.mark.usefixtures("pg_required")
def test_plain_postgresql_url_works_against_the_real_server():
    from sqlalchemy import make_url

    u = make_url(PG_URL)
    plain = u.set(drivername="postgresql").render_as_string(hide_password=False)
    assert plain.startswith("postgresql://")
    e = make_engine(plain)
    assert e.dialect.driver == "psycopg"
    with e.connect() as c:
        assert c.exec_driver_sql("select 1").scalar() == 1
    e.dispose()


def test_env_pg_url_is_the_plain_form():
    # CI exports the URL as users write it (.ci/pg.sh); the driver suffix must not be needed.
    if PG_URL:
        assert PG_URL.startswith("postgresql://"), PG_URL
    assert "psycopg2" not in (ROOT / ".ci" / "pg.sh").read_text()
    assert os.path.exists(ROOT / ".ci" / "pg.sh")


def test_migrations_build_exactly_the_models(tmp_path):
    """The schema Alembic builds (every migration, in order) is the one ``storage.models``
    declares: a model change without its migration fails here."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from storage.engine import make_engine
    from storage.migrate import upgrade
    from storage.models import Base

    e = make_engine(f"sqlite:///{tmp_path / 'm.db'}")
    upgrade(e)
    with e.connect() as c:
        ctx = MigrationContext.configure(c, opts={"compare_type": True})
        assert compare_metadata(ctx, Base.metadata) == []
