"""Frame writer, engine settings and migrations against SQLite."""

import threading
import time

import pytest
from sqlalchemy import func, select, text

from storage.engine import make_engine, write_transaction
from storage.frame import FrameRow, MalformedRecord
from storage.migrate import SchemaError, check, head_revision, upgrade
from storage.models import Episode, Frame
from storage.writer import FrameWriter
from tests.storage.helpers import row


def _episode(engine) -> int:
    def add(s):
        e = Episode(route="tiny-00", agent="weak", mode="headless")
        s.add(e)
        s.flush()
        return e.id

    return write_transaction(engine, add)


def _count(engine, **where) -> int:
    with engine.connect() as c:
        q = select(func.count()).select_from(Frame)
        for k, v in where.items():
            q = q.where(getattr(Frame, k) == v)
        return int(c.execute(q).scalar_one())


def test_sqlite_pragmas(sqlite_url):
    engine = make_engine(sqlite_url)
    with engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert c.exec_driver_sql("PRAGMA busy_timeout").scalar() == 5000


def test_migrations_and_startup_check(url):
    e = make_engine(url)
    with pytest.raises(SchemaError, match="hilobc db upgrade"):
        check(e)
    assert upgrade(e) == head_revision()
    check(e)
    with e.begin() as c:
        c.execute(text("UPDATE alembic_version SET version_num = 'ffff_from_the_future'"))
    with pytest.raises(SchemaError, match="unknown revision 'ffff_from_the_future'"):
        check(e)


def test_write_flush_read_back(engine):
    ep = _episode(engine)
    w = FrameWriter(engine, batch=16)
    for i in range(100):
        assert w.submit(row(ep, i, labelled=(i % 10 == 0), images=(i < 5)))
    assert w.flush(10)
    assert w.close()
    assert _count(engine, episode_id=ep) == 100
    assert _count(engine, intervention="manual") == 10
    with engine.connect() as c:
        f = c.execute(select(Frame).where(Frame.index == 0)).first()
        assert f.a_human == [-0.2, 0.0, 0.6] and f.img_left.startswith(b"\xff\xd8")
    assert w.stats.written == 100 and w.stats.dropped_unlabelled == 0


def test_episode_is_readable_while_written(engine):
    ep = _episode(engine)
    w = FrameWriter(engine, batch=8, flush_interval=0.05)
    seen = []
    for i in range(200):
        w.submit(row(ep, i))
        if i % 50 == 49:
            time.sleep(0.2)
            seen.append(_count(engine, episode_id=ep))
    w.close()
    assert seen == sorted(seen) and 0 < seen[0] < 200


def _block_writes(engine):
    """A connection holding the write lock on frames (SQLite: the database; PG: the table)."""
    raw = engine.raw_connection()
    cur = raw.cursor()
    if engine.dialect.name == "sqlite":
        cur.execute("BEGIN IMMEDIATE")
    else:
        cur.execute("LOCK TABLE frames IN EXCLUSIVE MODE")
    return raw, cur


def _release(raw, cur) -> None:
    cur.execute("ROLLBACK") if raw.driver_connection.__class__.__module__.startswith(
        "sqlite3"
    ) else raw.rollback()
    raw.close()


def test_full_queue_drops_only_unlabelled_frames(engine):
    ep = _episode(engine)
    # Hold the write lock so the writer cannot commit while we flood a tiny queue.
    raw, cur = _block_writes(engine)
    w = FrameWriter(engine, max_queue=8, batch=4)
    results = [w.submit(row(ep, i, labelled=(i % 3 == 0))) for i in range(300)]
    _release(raw, cur)
    assert w.close(timeout=30)
    n_lab = sum(1 for i in range(300) if i % 3 == 0)
    assert _count(engine, intervention="manual") == n_lab  # every corrective pair kept
    assert w.stats.dropped_unlabelled > 0
    assert results.count(False) == w.stats.dropped_unlabelled
    assert _count(engine) == 300 - w.stats.dropped_unlabelled


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"a_base": (2.0, 0.0, 0.0)}, "out of range"),
        ({"a_base": (0.0, 0.0)}, "3 values"),
        ({"motion": (float("nan"),)}, "finite"),
        ({"intervention": "telepathy"}, "intervention must be one of"),
        ({"intervention": "manual"}, "needs a_human"),
        ({"a_human": (0.0, 0.0, 0.0)}, "intervention is 'none'"),
        ({"episode_id": 0}, "episode_id"),
        ({"img_left": b"PNG..."}, "JPEG"),
        ({"p_to": 1.5}, "p_to"),
    ],
)
def test_malformed_records_are_rejected_with_a_reason(kwargs, reason):
    base = dict(
        episode_id=1,
        index=0,
        time=0.0,
        motion=(0.0,) * 12,
        a_base=(0.0, 0.0, 0.0),
        a_human=None,
        a_exec=(0.0, 0.0, 0.0),
    )
    base.update(kwargs)
    with pytest.raises(MalformedRecord, match=reason):
        FrameRow(**base)


def test_writer_rejects_non_rows(engine):
    w = FrameWriter(engine)
    with pytest.raises(MalformedRecord):
        w.submit({"episode_id": 1})  # type: ignore[arg-type]
    w.close()


def _read_only_engine(engine, url):
    if engine.dialect.name == "sqlite":
        path = url.split("///", 1)[1]
        return make_engine(f"sqlite:///file:{path}?mode=ro&uri=true")
    from sqlalchemy import create_engine

    return create_engine(url, connect_args={"options": "-c default_transaction_read_only=on"})


def test_read_only_database_gives_clear_error_and_keeps_running(engine, url):
    ep = _episode(engine)
    ro = _read_only_engine(engine, url)
    w = FrameWriter(ro, batch=4, flush_interval=0.05)
    for i in range(10):
        w.submit(row(ep, i, labelled=True))
    assert not w.flush(timeout=1.0)
    assert w.stats.errors > 0 and "read-only" in (w.stats.last_error or "")
    assert w.unwritten == 10  # kept, not lost
    assert w._thread.is_alive()
    w._stop.set()
    ro.dispose()


def test_write_transaction_retries_on_busy(sqlite_url):
    engine = make_engine(sqlite_url)
    upgrade(engine)
    ep = _episode(engine)
    blocker = engine.raw_connection()
    blocker.execute("BEGIN IMMEDIATE")
    threading.Timer(0.5, lambda: (blocker.execute("ROLLBACK"), blocker.close())).start()

    def bump(s):
        e = s.get(Episode, ep)
        e.ds = (e.ds or 0.0) + 1.0
        return e.ds

    # busy_timeout waits out the lock holder; the transaction then commits.
    assert write_transaction(engine, bump) == 1.0


def test_intervention_segments_are_queryable(engine):
    from storage.queries import intervention_segments

    ep = _episode(engine)
    w = FrameWriter(engine)
    kinds = ["none"] * 5 + ["manual"] * 4 + ["none"] * 3 + ["prompt"] * 2 + ["manual"] * 3
    for i, k in enumerate(kinds):
        r = row(ep, i, labelled=k != "none")
        if k == "prompt":
            r = FrameRow(**{**r.__dict__, "intervention": "prompt", "prompt": "slow down"})
        w.submit(r)
    w.close()
    segs = intervention_segments(engine, ep)
    assert [(s.kind, s.start, s.end) for s in segs] == [
        ("manual", 5, 8),
        ("prompt", 12, 13),
        ("manual", 14, 16),
    ]
    assert segs[0].frames == 4


def test_write_transaction_retries_the_whole_transaction_once_on_busy(engine):
    """One injected 'database is locked' mid-transaction: two attempts, the first rolled back
    (its insert is gone), exactly one commit."""
    import sqlite3

    from sqlalchemy import func, select
    from sqlalchemy.exc import OperationalError

    from storage.engine import write_transaction
    from storage.models import Episode

    attempts = []

    def add(s):
        attempts.append(1)
        s.add(Episode(route=f"tiny-0{len(attempts)}", agent="weak", mode="headless"))
        s.flush()
        if len(attempts) == 1:
            raise OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked"))
        return len(attempts)

    assert write_transaction(engine, add, backoff=0.001) == 2
    assert len(attempts) == 2
    with engine.connect() as c:
        routes = c.execute(select(Episode.route)).scalars().all()
    assert routes == ["tiny-02"]  # the first attempt's row was rolled back
    # With no retries allowed the same failure surfaces, and nothing is committed.
    attempts.clear()
    with pytest.raises(OperationalError, match="locked"):
        write_transaction(engine, add, retries=0)
    with engine.connect() as c:
        assert c.execute(select(func.count()).select_from(Episode)).scalar_one() == 1
