"""Claiming queued rounds: every round goes to exactly one claimer, also under contention, on
SQLite and PostgreSQL."""

import threading

import pytest
from sqlalchemy import select

from storage.engine import make_engine
from storage.migrate import upgrade
from tests.storage.conftest import _fresh_pg, need_pg
from trainer.worker import claim_next
from workflow.round_queue import RoundBusy, queue_round


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path):
    if request.param == "postgresql":
        need_pg()
        url = _fresh_pg()
    else:
        url = f"sqlite:///{tmp_path / 'w.db'}"
    e = make_engine(url)
    upgrade(e)
    yield e
    e.dispose()


def test_each_round_is_claimed_once(engine):
    ids = [queue_round(engine, "request", {"agent": "weak"}, only_one=False) for _ in range(20)]
    with pytest.raises(RoundBusy, match="already queued"):  # the live server's rule
        queue_round(engine, "request", {"agent": "weak"})
    got: list[int] = []
    lock = threading.Lock()

    def claimer() -> None:
        while (rid := claim_next(engine)) is not None:
            with lock:
                got.append(rid)

    ts = [threading.Thread(target=claimer) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    assert sorted(got) == ids  # all claimed, none twice
    assert claim_next(engine) is None
    with pytest.raises(ValueError, match="trigger"):
        queue_round(engine, "whim", {})


def _status(engine, rid: int) -> tuple[str, str | None]:
    from storage.models import TrainingRound

    with engine.connect() as c:
        r = c.execute(
            select(TrainingRound.status, TrainingRound.error).where(TrainingRound.id == rid)
        ).one()
    return r.status, r.error


def test_requested_rounds_go_first_and_show_their_place(engine):
    from sqlalchemy.orm import Session

    from storage.models import TrainingRound
    from workflow.round_queue import round_out

    auto = [queue_round(engine, "capacity", {}, only_one=False) for _ in range(2)]
    asked = queue_round(engine, "request", {}, only_one=False)
    with Session(engine) as s:
        pos = {r.id: round_out(r)["queue_position"] for r in s.scalars(select(TrainingRound))}
    assert pos == {asked: 1, auto[0]: 2, auto[1]: 3}
    assert [claim_next(engine) for _ in range(3)] == [asked, *auto]
    with Session(engine) as s:
        assert {round_out(r)["queue_position"] for r in s.scalars(select(TrainingRound))} == {None}


def test_a_request_supersedes_a_queued_automatic_round_not_a_running_one(engine):
    auto = queue_round(engine, "capacity", {})
    with pytest.raises(RoundBusy, match="already queued"):  # automatic after automatic
        queue_round(engine, "bottleneck", {})
    asked = queue_round(engine, "request", {})
    assert _status(engine, auto) == ("cancelled", "superseded by a requested round")
    assert claim_next(engine) == asked
    with pytest.raises(RoundBusy, match=f"round {asked} is already running"):
        queue_round(engine, "request", {})
