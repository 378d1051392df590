"""The served model's validation (the live server's prevalidation) after its trainer was cut
off: a run killed past its grace at a server's stop is recorded as an evaluation that was cut
off (not with a round's words), and it is queued again at the next look, as a run the trainer
was asked to stop is; one that failed by itself is not retried."""

import socket

from sqlalchemy import select

from storage import registry
from storage.engine import write_transaction
from storage.lifecycle import RECOVERED_EVALUATION, recover
from storage.models import Evaluation
from storage.schema import open_database
from workflow.evaluations import CUT_OFF_RETRIES, queue_prevalidation

LIVE = {"agent": "weak", "scale": "ci"}
DEAD = f"{socket.gethostname()}:999999999:1"  # no such process


def _set(engine, eid: int, **kw) -> None:
    def do(s):
        ev = s.get(Evaluation, eid)
        for k, v in kw.items():
            setattr(ev, k, v)

    write_transaction(engine, do)


def test_a_cut_off_prevalidation_is_recorded_as_such_and_queued_again(tmp_path):
    e = open_database(f"sqlite:///{tmp_path / 'p.db'}")
    write_transaction(
        e, lambda s: registry.register_in(s, "/m/pi0.safetensors", "ab" * 32, {}, role="pi0")
    )
    first = queue_prevalidation(e, LIVE)
    assert first is not None and queue_prevalidation(e, LIVE) is None  # queued once
    _set(e, first, status="running", owner=DEAD)  # its trainer was killed mid-run
    assert recover(e)["rounds"] == 1
    with e.connect() as c:
        status, error = c.execute(
            select(Evaluation.status, Evaluation.error).where(Evaluation.id == first)
        ).one()
    assert status == "failed" and error == RECOVERED_EVALUATION and "round" not in error
    second = queue_prevalidation(e, LIVE)
    assert second is not None and second != first  # cut off: measured again
    _set(e, second, status="failed", error="ValueError: the checkpoint does not load")
    assert queue_prevalidation(e, LIVE) is None  # failed by itself: not retried every look


def test_a_model_that_crashes_its_trainer_every_time_is_not_validated_in_a_loop(tmp_path):
    e = open_database(f"sqlite:///{tmp_path / 'p.db'}")
    write_transaction(
        e, lambda s: registry.register_in(s, "/m/pi0.safetensors", "ab" * 32, {}, role="pi0")
    )
    runs = []
    while (eid := queue_prevalidation(e, LIVE)) is not None and len(runs) < 10:
        runs.append(eid)
        _set(e, eid, status="running", owner=DEAD)  # the trainer dies on it, every time
        recover(e)
    assert len(runs) == 1 + CUT_OFF_RETRIES, runs


def test_a_prevalidation_recovered_under_the_old_wording_is_retried(tmp_path):
    e = open_database(f"sqlite:///{tmp_path / 'p.db'}")
    write_transaction(
        e, lambda s: registry.register_in(s, "/m/pi0.safetensors", "ab" * 32, {}, role="pi0")
    )
    first = queue_prevalidation(e, LIVE)
    old = ("its process ended mid-round (killed or crashed; marked failed at the next start); "
           "its candidate, if any, was never promoted")  # fmt: skip
    _set(e, first, status="failed", error=old)
    assert queue_prevalidation(e, LIVE) not in (None, first)
