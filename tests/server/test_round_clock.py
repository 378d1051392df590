"""A live round's clock as the API and the Training tab show it: elapsed time, the ETA from
the epochs' and the validation routes' pace, and the panel's line for it."""

import re
import time

import pytest
from sqlalchemy.orm import Session

from storage.engine import make_engine
from storage.migrate import upgrade
from storage.models import Evaluation, TrainingRound
from webui.training_tab import round_clock
from workflow.round_queue import round_out
from workflow.scales import route_sets


@pytest.fixture
def engine(tmp_path):
    e = make_engine(f"sqlite:///{tmp_path / 'c.db'}")
    upgrade(e)
    yield e
    e.dispose()


def _add(s: Session, status: str, progress: dict) -> TrainingRound:
    r = TrainingRound(status=status, trigger="request",
                      metrics={"progress": progress, "extra": {"live": {"scale": "smoke"}}})  # fmt: skip
    s.add(r)
    s.flush()
    return r


def test_elapsed_and_eta_while_training_and_validating(engine):
    now = time.time()
    n_val = len(route_sets("smoke")["validate"])
    with Session(engine) as s:
        train = {"phase": "training", "started": now - 100, "phase_started": now - 100,
                 "epoch": 2, "epochs": 4}  # fmt: skip
        r = _add(s, "running", train)
        out = round_out(r)
        assert out["elapsed_s"] == pytest.approx(100, abs=2)
        assert out["eta_s"] is None  # validation's pace is not known before a round has finished
        assert out["eta_training_s"] == pytest.approx(100, abs=3)  # two epochs left at 50 s
        assert re.search(r"training ETA 1:(39|40|41|42), then validation", round_clock(out))
        _add(s, "finished", {"phase": "done", "started": now - 900, "finished": now - 500,
                             "route_s": 10.0})  # fmt: skip
        r2 = _add(s, "running", train)
        # Two epochs left at 50 s each, then both models over the validation routes at 10 s.
        assert round_out(r2)["eta_s"] == pytest.approx(100 + 2 * n_val * 10.0, abs=3)
        assert "training ETA" not in round_clock(round_out(r2))
        now = time.time()
        r3 = _add(s, "running", {"phase": "validating", "started": now - 300,
                                 "phase_started": now - 60, "routes_driven": 3,
                                 "routes_done": 3, "routes_total": 8,
                                 "route": "pi_opt short-01"})  # fmt: skip
        o3 = round_out(r3)
        assert o3["eta_s"] == pytest.approx(60 / 3 * 5, abs=2)
        line = round_clock(o3)
        assert re.search(r"elapsed 5:0\d · ETA 1:(39|40|41|42) · ", line), line
        assert "validation route 3/8 (pi_opt short-01)" in line
        done = round_out(s.get(TrainingRound, 2))  # ended: its span, no ETA
        assert done["elapsed_s"] == pytest.approx(400, abs=1) and done["eta_s"] is None
        q = _add(s, "queued", {"phase": "queued"})
        assert round_clock(round_out(q)) == " · position 1 in the queue"


def test_the_training_eta_counts_down_within_an_epoch(engine):
    """The pace is the finished epochs' (60 s each here), less the time spent since the last
    one ended; from the phase's start it grew while an epoch ran (a newcomer's trial read 261,
    307, 353 ... s at 15 s intervals). The finished epochs' losses show as they come."""
    now = time.time()
    rows = [{"epoch": 1, "loss": 0.5, "l_act": 0.1, "l_to": 0.3, "l_brk": 0.1, "val_da": None}]
    with Session(engine) as s:
        etas = []
        for since in (10.0, 25.0, 40.0):  # readings while epoch 2 of 4 runs
            r = _add(s, "running", {"phase": "training", "started": now - 60 - since,
                                    "phase_started": now - 60 - since, "epoch": 1,
                                    "epochs": 4, "epoch_ended": now - since,
                                    "losses": rows})  # fmt: skip
            etas.append(round_out(r)["eta_training_s"])
        assert etas == pytest.approx([170, 155, 140], abs=2), etas
        assert round_out(r)["losses"] == rows  # before the round's history is written
        late = _add(s, "running", {"phase": "training", "started": now - 400,
                                   "phase_started": now - 400, "epoch": 1, "epochs": 2,
                                   "epoch_ended": now - 300})  # fmt: skip
        assert round_out(late)["eta_training_s"] == 0.0  # past its pace: never negative


def test_a_round_that_ended_midway_stops_its_clock(engine, monkeypatch):
    """A cancelled (or failed) round never reaches the done phase: its elapsed time is its span
    to ``finished_at``, not a clock that keeps running; read back as SQLite hands it (a naive
    UTC time) on a machine whose local time is not UTC."""
    from datetime import UTC, datetime, timedelta

    monkeypatch.setenv("TZ", "America/New_York")
    time.tzset()
    try:
        with Session(engine) as s:
            r = _add(s, "cancelled", {"phase": "training", "started": time.time() - 60,
                                      "epoch": 1, "epochs": 4})  # fmt: skip
            r.finished_at = datetime.now(UTC) - timedelta(seconds=20)
            s.commit()
            rid = r.id
        with Session(engine) as s:
            r = s.get(TrainingRound, rid)
            assert r.finished_at.tzinfo is None  # what SQLite gives back
            out = round_out(r)
            assert out["elapsed_s"] == pytest.approx(40, abs=2) and out["eta_s"] is None
            time.sleep(1.1)
            assert round_out(r)["elapsed_s"] == out["elapsed_s"]
    finally:
        monkeypatch.delenv("TZ")
        time.tzset()


def test_a_queued_round_says_what_it_waits_for(engine):
    """A trainer runs one job at a time: a round queued while the served model's validation (a
    prevalidation) or another evaluation runs says so, in the API and on the Training tab."""
    with Session(engine) as s:
        q = _add(s, "queued", {"phase": "queued"})
        assert round_out(q)["waiting_for"] is None
        ev = Evaluation(suite="validation", agent="weak", status="running", spec={})
        s.add(ev)
        s.flush()
        out = round_out(q)
        assert out["waiting_for"].startswith(f"evaluation {ev.id}: the served model's")
        assert "reuses its result" in round_clock(out)
        ev.suite = "long"
        s.flush()
        assert round_out(q)["waiting_for"] == (f"evaluation {ev.id} (long) runs first: a "
                                               "trainer runs one job at a time")  # fmt: skip
        ev.status = "finished"
        s.flush()
        assert round_out(q)["waiting_for"] is None
        assert round_out(_add(s, "running", {"phase": "training"}))["waiting_for"] is None


def test_a_live_round_validates_two_routes_at_a_time_where_cores_allow():
    from workflow.rounds import live_rounds_config, live_validation_workers

    assert [live_validation_workers(c) for c in (1, 2, 3, 4, 16)] == [1, 2, 2, 2, 2]
    url = "sqlite:///unused.db"
    assert live_rounds_config(url, {}).workers == live_validation_workers()
    assert (
        live_rounds_config(url, {"validation_workers": None}).workers == live_validation_workers()
    )
    cfg = live_rounds_config(url, {"validation_workers": 3, "agent": "medium", "scale": "ci"})
    assert (cfg.workers, cfg.agent, cfg.scale, cfg.rounds) == (3, "medium", "ci", 1)


def test_a_queued_evaluation_says_where_it_stands(engine):
    """Rounds go before evaluations in a trainer's queue: a queued evaluation says which job
    holds it, and its place among the queued evaluations."""
    from workflow.evaluations import eval_out

    with Session(engine) as s:
        a = Evaluation(suite="long", agent="weak", status="queued", spec={})
        b = Evaluation(suite="tiny", agent="weak", status="queued", spec={})
        s.add_all([a, b])
        s.flush()
        assert [eval_out(e)["queue_position"] for e in (a, b)] == [1, 2]
        assert eval_out(b)["waiting_for"] is None
        r = _add(s, "running", {"phase": "training"})
        assert eval_out(b)["waiting_for"] == (f"round {r.id} goes first: a trainer runs rounds "
                                              "before evaluations")  # fmt: skip
        r.status = "finished"
        a.status = "running"
        s.flush()
        assert eval_out(b)["waiting_for"] == (f"evaluation {a.id} runs first: a trainer runs "
                                              "one job at a time")  # fmt: skip
        assert eval_out(b)["queue_position"] == 1 and eval_out(a)["queue_position"] is None
