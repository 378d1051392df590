"""The promotion guard: a round's conclusion (``workflow.rounds.conclude_round``) given validation
figures on either side of the rule; what the registry then records and which model is active,
so served (the live server's watcher serves the registry's active version)."""

from __future__ import annotations

import time

import pytest

from storage import registry
from storage.engine import write_transaction
from storage.schema import open_database
from workflow import rounds
from workflow.rounds import RoundsConfig, conclude_round

ROUTES = ["s4/tiny-00", "s4/tiny-01", "s4/short-00", "s4/short-01"]
OPT = [60.0, 62.0, 58.0, 61.0]  # pi_opt's validation DS per route


def _val(ds: list[float]) -> dict:
    return {"ds": round(sum(ds) / len(ds), 2), "rc": 0.0, "is": 0.0,
            "routes": dict(zip(ROUTES, ds, strict=True)), "groups": {}}  # fmt: skip


@pytest.fixture
def world(tmp_path):
    """A registry with pi_0 (active) and one trained candidate."""
    url = f"sqlite:///{tmp_path / 'p.db'}"
    e = open_database(url)
    pi0 = write_transaction(
        e, lambda s: registry.register_in(s, "/m/pi0.safetensors", "ab" * 32, {}, role="pi0")
    )
    cand = write_transaction(
        e,
        lambda s: registry.register_in(
            s, "/m/c.safetensors", "cd" * 32, {}, role="candidate", parent_id=pi0
        ),
    )
    yield e, RoundsConfig(url=url, agent="weak", supervisor="experienced", rounds=1), pi0, cand
    e.dispose()


def _conclude(monkeypatch, world, cand_ds: list[float]) -> dict:
    e, cfg, pi0, cand = world
    figures = {pi0: _val(OPT), cand: _val(cand_ds)}
    seen: list[int] = []

    def fake_validate(cfg_, rec, ids, desc, on_route=None, on_row=None):
        assert sorted(ids) == sorted(ROUTES)
        seen.append(rec.id)
        return figures[rec.id]

    monkeypatch.setattr(rounds, "validate", fake_validate)
    out = {"round": 7, "model_version": cand,
           "history": [{"loss": 1.0, "l_act": 0.5, "l_to": 0.5}], "dataset": {"samples": 10}}  # fmt: skip
    summary = conclude_round(e, cfg, out, registry.get(e, pi0), ROUTES, 1, "capacity")
    assert sorted(seen) == sorted([pi0, cand])  # both were validated, on the same routes
    return summary


def test_a_clearly_better_candidate_is_promoted_and_served(monkeypatch, world):
    e, _, pi0, cand = world
    s = _conclude(monkeypatch, world, [x + 15.0 for x in OPT[:2]] + [x + 14.0 for x in OPT[2:]])
    assert s["promoted"] is True and s["active"] == cand
    assert registry.get(e, cand).status == "active"
    assert registry.active(e).id == cand  # what the server's watcher now loads and serves
    assert registry.get(e, pi0).status != "active"


@pytest.mark.parametrize(
    "cand_ds",
    [
        [x - 15.0 for x in OPT],  # clearly worse
        list(OPT),  # no better: a tie is not a win
    ],
    ids=["worse", "tie"],
)
def test_a_candidate_that_does_not_win_is_rejected_and_never_active(monkeypatch, world, cand_ds):
    e, _, pi0, cand = world
    s = _conclude(monkeypatch, world, cand_ds)
    assert s["promoted"] is False and s["active"] == pi0
    assert registry.get(e, cand).status == "rejected"
    assert registry.active(e).id == pi0  # pi_opt keeps serving
    assert s["val_ds"] == _val(cand_ds)["ds"] and s["val_ds_opt"] == _val(OPT)["ds"]


def _worse_checkpoint(path) -> dict:
    """The shipped pi_0 made to take over (P_to ~ 1) and steer hard right on every frame."""
    import torch

    from trainer.agent import resolve_model
    from trainer.checkpoint import load_checkpoint, save_checkpoint

    net, _ = load_checkpoint(resolve_model("pi0").path)
    with torch.no_grad():
        for head, bias in ((net.head_act, [4.0, 0.0, -6.0]), (net.head_to, [8.0]),
                           (net.head_brake, [-8.0])):  # fmt: skip
            head.weight.zero_()
            head.bias.copy_(torch.tensor(bias))
    return save_checkpoint(net, path, parent=1)


def worse_training(tmp_path):
    """A stand-in for ``workflow.training.run_training`` that registers the worse model
    (:func:`_worse_checkpoint`) as the round's candidate, in no time."""

    def train(url, **kw):
        e = open_database(url)
        man = _worse_checkpoint(tmp_path / "worse.safetensors")
        vid = write_transaction(e, lambda s: registry.register_in(
            s, str(tmp_path / "worse.safetensors"), man["sha256"], man["config"],
            role="candidate", parent_id=1))  # fmt: skip
        e.dispose()
        return {"round": kw["round_id"], "model_version": vid, "dataset": {"samples": 0},
                "history": [{"loss": 1.0, "l_act": 1.0, "l_to": 0.0}]}  # fmt: skip

    return train


@pytest.mark.server
@pytest.mark.slow
def test_a_worse_candidate_from_a_live_round_is_refused_and_never_served(tmp_path, monkeypatch):
    """The live server's round, with training replaced by a deliberately worse model: real
    validation (both models on the same routes and traffic), the promotion rule, the registry
    and the server that keeps serving pi_0, frame after frame."""
    import threading

    from fastapi.testclient import TestClient

    import workflow.training
    from server.app import create_app
    from tests.server.test_app import settings, wait_for
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    monkeypatch.setattr(workflow.training, "run_training", worse_training(tmp_path))
    with TestClient(create_app(settings(tmp_path, round_scale="ci"))) as c:
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        assert c.get("/api/session").json()["model_version"] == 1
        rid = c.post("/api/training/rounds").json()["id"]
        served: set = set()
        done = threading.Event()

        def watch() -> None:
            while not done.is_set():
                served.add(c.get("/api/session").json()["model_version"])
                done.wait(0.05)

        w = threading.Thread(target=watch)
        w.start()
        try:
            worker_main(c.app.state.settings.db_url, JOBS, once=True, threads=1)
            time.sleep(1.5)  # the registry watcher's poll: it would have swapped by now
        finally:
            done.set()
            w.join()
        r = c.get(f"/api/training/rounds/{rid}").json()
        assert r["status"] == "finished", r
        e = c.app.state.live.engine
        cand = max(m.id for m in registry.list_versions(e))
        sm = registry.get(e, cand).metrics
        val = next(v for k, v in sm.items() if k.startswith("val:"))
        opt = next(v for k, v in registry.get(e, 1).metrics.items() if k.startswith("val:"))
        assert val["ds"] < opt["ds"] - 10, (val, opt)  # it really is worse
        assert registry.get(e, cand).status == "rejected" and registry.active(e).id == 1
        assert served == {1}, served  # never served, not for one poll
        with e.connect() as conn:
            versions = {v for (v,) in conn.exec_driver_sql(
                "select distinct model_version_id from frames")}  # fmt: skip
        assert versions == {1}, versions  # every recorded frame was driven by pi_0
