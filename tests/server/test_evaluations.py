"""Evaluations of the live server (issue "guard" 10): a limit on open ones, a cancel route,
a running evaluation that shows its finished routes as it runs, and one that stops on a cancel
or on the worker's stop, within an episode step and with no scores stored."""

import threading
import time

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from server.app import create_app
from sim.jobs import stop_requested
from tests.server.test_app import settings, wait_for
from workflow.evaluations import MAX_OPEN

pytestmark = pytest.mark.server
LONG = {"suite": "s5/long-00,s5/long-01", "agent": "expert", "model": None}
"""Two long routes: minutes of driving, so a stop that works ends it long before."""


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("evals")
    with TestClient(create_app(settings(tmp, model=None))) as c:
        yield c


def status(c: TestClient, eid: int) -> dict:
    return c.get(f"/api/evaluations/{eid}").json()


def run_worker(c: TestClient, stop: threading.Event | None = None) -> threading.Thread:
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    t = threading.Thread(target=worker_main, args=(c.app.state.settings.db_url, JOBS, stop),
                         kwargs={"once": True}, daemon=True)  # fmt: skip
    t.start()
    return t


def test_open_evaluations_are_limited_and_a_queued_one_cancels_at_once(client):
    c = client
    ids = [c.post("/api/evaluations", json=LONG).json()["id"] for _ in range(MAX_OPEN)]
    r = c.post("/api/evaluations", json=LONG)
    assert r.status_code == 409 and "at most" in r.json()["detail"]
    for eid in ids:
        assert c.post(f"/api/evaluations/{eid}/cancel").json()["status"] == "cancelled"
        assert status(c, eid)["status"] == "cancelled"
    assert c.post(f"/api/evaluations/{ids[0]}/cancel").status_code == 409  # nothing to cancel
    assert c.post("/api/evaluations/99999/cancel").status_code == 404
    assert c.post("/api/evaluations", json=LONG).status_code == 202  # room again
    # The worker skips cancelled ones and takes the queued one: cancel it while it runs.
    eid = c.get("/api/evaluations").json()["evaluations"][0]["id"]
    t = run_worker(c)
    wait_for(lambda: status(c, eid)["status"] == "running", 30)
    time.sleep(1.0)
    t0 = time.monotonic()
    r = c.post(f"/api/evaluations/{eid}/cancel").json()
    assert r["status"] == "running" and "stops" in r["note"]
    t.join(30)
    assert not t.is_alive(), "the cancelled evaluation kept running"
    ev = status(c, eid)
    assert ev["status"] == "cancelled" and ev["routes"] == [] and not ev["groups"], ev
    assert time.monotonic() - t0 < 5.0
    assert not stop_requested().is_set()  # the cancel stopped this evaluation, not the worker


def test_the_worker_stop_ends_a_running_evaluation(client):
    c = client
    eid = c.post("/api/evaluations", json=LONG).json()["id"]
    stop = threading.Event()
    t = run_worker(c, stop)
    wait_for(lambda: status(c, eid)["status"] == "running", 30)
    time.sleep(1.0)
    t0 = time.monotonic()
    stop.set()
    t.join(30)
    assert not t.is_alive() and time.monotonic() - t0 < 5.0
    ev = status(c, eid)
    assert ev["status"] == "aborted" and ev["error"] == "the trainer stopped", ev
    stop_requested().clear()  # this process's flag (the worker is its own process in serve)


def test_a_running_evaluation_shows_its_finished_routes_and_a_cancel_drops_them(client):
    c = client
    ids = ["tiny-00", "tiny-01", "tiny-02", "tiny-03"]
    eid = c.post(
        "/api/evaluations", json={"suite": ",".join(ids), "agent": "expert", "model": None}
    ).json()["id"]
    assert status(c, eid)["routes_done"] == 0 and status(c, eid)["routes_total"] == 4
    t = run_worker(c)
    wait_for(lambda: status(c, eid)["routes_done"] >= 1, 120)
    ev = status(c, eid)
    assert ev["status"] == "running" and 1 <= ev["routes_done"] < 4, ev
    assert [r["route"] for r in ev["routes"]] == ids[: ev["routes_done"]]
    assert 0 <= ev["routes"][0]["ds"] <= 100 and not ev["groups"]  # groups only at the end
    from webui.training_tab import evaluation_line  # the Training tab's line for it

    assert f"route {ev['routes_done']}/4 done" in evaluation_line(ev)
    c.post(f"/api/evaluations/{eid}/cancel")
    t.join(30)
    ev = status(c, eid)
    assert ev["status"] == "cancelled" and ev["routes"] == [] and ev["routes_done"] == 0, ev


def _prevalidation(tmp_path, workers: int) -> tuple[str, int]:
    """A database whose pi_0 is the shipped one, with its validation (the live server's
    prevalidation at CI scale: 2 tiny routes, weak + pi_0) queued on ``workers`` workers."""
    from storage import registry
    from storage.schema import open_database
    from workflow.evaluations import queue_prevalidation
    from workflow.models import register_model

    url = f"sqlite:///{tmp_path / 'pre.db'}"
    e = open_database(url)
    registry.promote(e, register_model(e, "pi0", url).record.id, reason="pi0")
    eid = queue_prevalidation(e, {"agent": "weak", "scale": "ci", "validation_workers": workers})
    assert eid is not None
    e.dispose()
    return url, eid


def _row(url: str, eid: int) -> dict:
    from storage.models import Evaluation
    from storage.schema import open_database
    from workflow.evaluations import eval_out

    e = open_database(url)
    try:
        with Session(e) as s:
            return eval_out(s.get(Evaluation, eid))
    finally:
        e.dispose()


def _val_keys(url: str) -> list[str]:
    from storage import registry
    from storage.schema import open_database

    e = open_database(url)
    try:
        return [k for k in (registry.get(e, 1).metrics or {}) if k.startswith("val:")]
    finally:
        e.dispose()


def _worker(url: str) -> threading.Thread:
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    t = threading.Thread(target=worker_main, args=(url, JOBS), kwargs={"once": True}, daemon=True)
    t.start()
    return t


def test_a_cancelled_prevalidation_on_two_workers_stops_and_keeps_nothing(tmp_path):
    """The served model's validation runs its routes in a pool of worker processes: a cancel
    reaches them (it did not: the flag was this process's, and the pool drove on to the end and
    kept the scores in the registry)."""
    from storage.schema import open_database
    from workflow.evaluations import cancel_evaluation

    url, eid = _prevalidation(tmp_path, workers=2)
    t = _worker(url)
    wait_for(lambda: _row(url, eid)["status"] == "running", 60)
    time.sleep(6.0)  # the pool is up and driving
    e = open_database(url)
    t0 = time.monotonic()
    assert cancel_evaluation(e, eid) == "running"
    e.dispose()
    t.join(60)
    took = time.monotonic() - t0
    assert not t.is_alive(), "the cancelled prevalidation kept running"
    ev = _row(url, eid)
    assert ev["status"] == "cancelled" and ev["routes"] == [] and not ev["groups"], ev
    assert _val_keys(url) == []  # no score for a partial run, not in the registry either
    # 1-5 s here (workers still importing torch stop when their job starts); the two routes
    # take 12 s or more.
    assert took < 10.0, took
    assert not stop_requested().is_set()  # this evaluation's stop, not the worker's


@pytest.mark.slow
def test_a_prevalidation_shows_its_routes_as_they_finish(tmp_path):
    url, eid = _prevalidation(tmp_path, workers=1)
    t = _worker(url)
    wait_for(lambda: _row(url, eid)["routes_done"] >= 1 or not t.is_alive(), 240)
    ev = _row(url, eid)
    assert ev["status"] == "running" and ev["routes_done"] == 1, ev  # one of two, mid-run
    assert ev["routes_total"] == 2 and 0 <= ev["routes"][0]["ds"] <= 100, ev
    t.join(240)
    ev = _row(url, eid)
    assert ev["status"] == "finished" and ev["routes_done"] == 2 and ev["groups"], ev
    assert _val_keys(url) == ["val:weak:ci"]
