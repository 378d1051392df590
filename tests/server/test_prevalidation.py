"""The served model's validation, measured ahead of a live round (issue "cockpit" 4): the server
queues it once per model while no round is open, the trainer runs it as the round would, and a
round requested afterwards drives only its candidate."""

import threading
import time

import pytest
from fastapi.testclient import TestClient

from storage import registry
from tests.server.test_app import settings, wait_for
from tests.server.test_promotion import worse_training

pytestmark = [pytest.mark.server, pytest.mark.slow]
LONG = {"suite": "s5/long-00,s5/long-01", "agent": "expert", "model": None}


def evaluations(c: TestClient) -> list[dict]:
    return c.get("/api/evaluations").json()["evaluations"]


def test_a_round_reuses_the_validation_measured_while_the_supervisor_drove(tmp_path, monkeypatch):
    import workflow.training
    from server.app import create_app
    from trainer.worker import worker_main
    from workflow.evaluations import PREVALIDATION
    from workflow.jobs import JOBS

    monkeypatch.setattr(workflow.training, "run_training", worse_training(tmp_path))
    st = settings(tmp_path, round_scale="ci", trainer_mode="external", round_prevalidate=True)
    with TestClient(create_app(st)) as c:
        url = c.app.state.settings.db_url
        wait_for(lambda: any(ev["suite"] == PREVALIDATION for ev in evaluations(c)), 30)
        (pre,) = evaluations(c)
        assert pre["status"] == "queued" and pre["model_version"] == 1, pre
        # It does not take a requested evaluation's place.
        ids = [c.post("/api/evaluations", json=LONG) for _ in range(2)]
        assert [r.status_code for r in ids] == [202, 202], [r.json() for r in ids]
        for r in ids:
            c.post(f"/api/evaluations/{r.json()['id']}/cancel")
        worker_main(url, JOBS, once=True, threads=1)
        ev = c.get(f"/api/evaluations/{pre['id']}").json()
        assert ev["status"] == "finished", ev
        assert sorted(r["route"] for r in ev["routes"]) == ["s4/tiny-00", "s4/tiny-01"]
        e = c.app.state.live.engine
        kept = {k: v for k, v in registry.get(e, 1).metrics.items() if k.startswith("val:")}
        assert len(kept) == 1, kept
        (opt_val,) = kept.values()
        assert opt_val["routes"] == {r["route"]: r["ds"] for r in ev["routes"]}
        time.sleep(5.0)  # two looks of the trigger loop: measured once, not queued again
        assert [x["suite"] for x in evaluations(c)].count(PREVALIDATION) == 1

        rid = c.post("/api/training/rounds").json()["id"]
        drove: list[str] = []
        import workflow.validation

        real = workflow.validation.validate

        def counting(cfg, rec, ids, desc, on_route=None, on_row=None):
            drove.append(desc)
            return real(cfg, rec, ids, desc, on_route, on_row)

        monkeypatch.setattr(workflow.validation, "validate", counting)
        monkeypatch.setattr("workflow.rounds.validate", counting)
        t = threading.Thread(target=worker_main, args=(url, JOBS), kwargs={"once": True})
        t.start()
        t.join(300)
        r = c.get(f"/api/training/rounds/{rid}").json()
        assert r["status"] == "finished", r
        assert len(drove) == 1 and drove[0].startswith("validate candidate"), drove
        pr = r["progress"]
        assert pr["val_drives"] == 2 and set(pr["validation"]) == {"candidate"}, pr
        assert pr["routes_done"] == pr["routes_total"] == pr["routes_driven"] == 2, pr
        assert r["summary"]["val_ds_opt"] == opt_val["ds"], r["summary"]
