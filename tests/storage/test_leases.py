"""Leases on running rounds and evaluations (issue "deploy"): a trainer on another host cannot be
seen by pid, so its heartbeat decides. One whose heartbeat is older than the lease is failed by
any process's recovery pass; a fresh or beating one is left running; the trainer worker beats
while it works."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from storage.engine import make_engine, write_transaction
from storage.lifecycle import LEASE_LOST, heartbeat, recover
from storage.migrate import upgrade
from storage.models import Evaluation, TrainingRound

ELSEWHERE = "another-host:4242:1"  # a live process on another machine, as far as pids can tell


def _engine(url):
    e = make_engine(url)
    upgrade(e)
    return e


def _add(engine, table, beat_age_s: float | None) -> int:
    now = datetime.now(UTC)

    def add(s):
        kw = {"trigger": "request"} if table is TrainingRound else {"suite": "tiny-00",
                                                                     "agent": "weak"}  # fmt: skip
        r = table(status="running", owner=ELSEWHERE, **kw, heartbeat_at=None if beat_age_s is None
                  else now - timedelta(seconds=beat_age_s))  # fmt: skip
        s.add(r)
        s.flush()
        return r.id

    return write_transaction(engine, add)


def _status(engine, table, rid) -> tuple[str, str | None]:
    with Session(engine) as s:
        r = s.get(table, rid)
        return r.status, r.error


def test_a_lapsed_lease_is_failed_and_a_live_one_is_not(url):
    e = _engine(url)
    for table in (TrainingRound, Evaluation):
        lapsed, fresh, never = (_add(e, table, a) for a in (120.0, 1.0, None))
        got = recover(e)
        assert got["rounds"] >= 1
        assert _status(e, table, lapsed) == ("failed", LEASE_LOST)
        assert _status(e, table, fresh) == ("running", None)
        assert _status(e, table, never) == ("running", None)  # no lease: the pid rule only
    e.dispose()


def test_a_heartbeat_renews_the_lease(url, monkeypatch):
    e = _engine(url)
    rid = _add(e, TrainingRound, 120.0)
    heartbeat(e, TrainingRound, rid)
    assert recover(e) == {"episodes": 0, "rounds": 0}
    assert _status(e, TrainingRound, rid) == ("running", None)
    monkeypatch.setenv("HILOBC_LEASE_S", "0.3")
    time.sleep(0.5)
    recover(e)
    assert _status(e, TrainingRound, rid) == ("failed", LEASE_LOST)
    e.dispose()


def test_the_worker_beats_while_it_works(sqlite_url, monkeypatch):
    """The worker holds the lease over a job that runs three leases long: the round is never
    failed by a recovery pass running beside it, and it beat several times."""
    from trainer.worker import Jobs, worker_main

    monkeypatch.setenv("HILOBC_LEASE_S", "0.6")  # beats every 0.1 s
    e = _engine(sqlite_url)
    rid = write_transaction(e, lambda s: _queued(s))
    beats: list[datetime] = []
    stop = threading.Event()

    def watch() -> None:
        while not stop.is_set():
            recover(e)
            with Session(e) as s:
                h = s.scalars(select(TrainingRound.heartbeat_at)
                              .where(TrainingRound.id == rid)).one()  # fmt: skip
            if h is not None and (not beats or h != beats[-1]):
                beats.append(h)
            time.sleep(0.05)

    t = threading.Thread(target=watch)
    t.start()
    try:
        worker_main(sqlite_url, Jobs(_slow_job), once=True)
    finally:
        stop.set()
        t.join()
    status, error = _status(e, TrainingRound, rid)
    assert (status, error) == ("finished", None)
    assert len(beats) >= 5, beats
    e.dispose()


def _queued(s) -> int:
    r = TrainingRound(status="queued", trigger="request")
    s.add(r)
    s.flush()
    return r.id


def _slow_job(url: str, rid: int, stop: threading.Event) -> None:
    """A job three leases long that then finishes its round (if it was not failed meanwhile)."""
    time.sleep(1.8)
    e = make_engine(url)

    def finish(s):
        r = s.get(TrainingRound, rid)
        if r.status == "running":
            r.status = "finished"

    write_transaction(e, finish)
    e.dispose()
