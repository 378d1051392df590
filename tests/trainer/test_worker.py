"""Claiming queued rounds: every round goes to exactly one claimer, also under contention, on
SQLite and PostgreSQL."""

import threading

import pytest

from server.rounds import RoundBusy, queue_round
from storage.engine import make_engine
from storage.migrate import upgrade
from tests.storage.conftest import _fresh_pg, need_pg
from trainer.worker import claim_next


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
