"""Online rounds: the triggers, and `hilobc rounds` end to end from an empty database (resume,
an orphaned round marked failed, promotion or refusal recorded), and the collection-wide
intervention budget shared by workers."""

import json
import sqlite3
import threading

import pytest

from tests.server.helpers import cli, run_cli
from workflow.round_queue import RoundTrigger, TriggerConfig
from workflow.rounds import RoundsConfig
from workflow.scales import SCALES, route_sets


def test_capacity_trigger_fires_at_n_new_intervention_frames():
    t = RoundTrigger(TriggerConfig(capacity=100))
    assert t.fired(99) is None
    assert t.fired(100) == "capacity"


def test_bottleneck_fires_when_the_rolling_rate_rises_or_ds_falls():
    t = RoundTrigger(TriggerConfig(capacity=10**6, window=3, rate_rise=0.05, ds_drop=10.0))
    for _ in range(3):
        t.observe(80.0, 10, 1000)  # 1 % interventions: the reference window
    assert t.fired(0) is None
    t.observe(80.0, 100, 1000)  # one bad episode: rolling rate 4 %, not yet 6 %
    assert t.fired(0) is None
    t.observe(80.0, 100, 1000)  # rolling rate 7 %: > 1 % + 5 %
    assert t.fired(0) == "bottleneck"
    t.rebase()
    for _ in range(3):
        t.observe(80.0, 10, 1000)
    for ds in (70.0, 60.0, 50.0):  # rolling DS 60 < 80 - 10
        t.observe(ds, 10, 1000)
    assert t.fired(0) == "bottleneck"


def test_a_request_from_another_thread_fires_once():
    t = RoundTrigger(TriggerConfig(capacity=10**6))
    th = threading.Thread(target=t.request)
    th.start()
    th.join()
    assert t.fired(0) == "request" and t.fired(0) is None


def test_route_sets_are_disjoint_from_each_other_and_from_the_evaluation_suite():
    from sim.hil.evaluate import resolve_suite

    evaluation = set(resolve_suite("full", 0))
    for scale in SCALES:
        sets = route_sets(scale)
        assert all(sets.values())
        names = [set(v) for v in sets.values()]
        for i, a in enumerate(names):
            assert not a & evaluation
            for b in names[i + 1 :]:
                assert not a & b


def test_bad_configs_are_refused(tmp_path, capsys):
    for kw in (
        dict(agent="expert"), dict(agent="learned"), dict(supervisor="nobody"),
        dict(rounds=0), dict(scale="huge"), dict(margin=-1.0), dict(capacity=0),
    ):  # fmt: skip
        base = dict(url=str(tmp_path / "x.db"), agent="weak", supervisor="experienced", rounds=1)
        with pytest.raises(ValueError):
            RoundsConfig(**(base | kw))
    p = cli(capsys, "rounds", "--agent", "weak", "--supervisor", "experienced", "--rounds", "1",
            "--db", str(tmp_path / "x.db"), "--init-model", "no-such-model", check=False)  # fmt: skip
    assert p.returncode == 2 and "no such checkpoint" in p.stderr
    assert list(tmp_path.iterdir()) == []


def _q(db, sql):
    with sqlite3.connect(db) as c:
        return c.execute(sql).fetchall()


@pytest.mark.slow
def test_rounds_from_an_empty_database_resume_and_fail_orphans(tmp_path):
    db = str(tmp_path / "loop.db")
    common = ("--agent", "weak", "--supervisor", "experienced", "--scale", "ci", "--db", db,
              "--out", str(tmp_path / "models"), "--threads", "1", "--json")  # fmt: skip
    p = run_cli("rounds", "--rounds", "1", *common)
    rows = json.loads(p.stdout)
    assert len(rows) == 1 and rows[0]["round"] == 1 and rows[0]["trigger"] == "capacity"
    r = rows[0]
    # pi_0 was pretrained first (D_Init collected), then deployment frames were recorded
    # with the active model's version and P_to.
    assert (
        json.loads(_q(db, "select config from model_versions where id = 1")[0][0])["role"] == "pi0"
    )
    assert (
        _q(db, "select count(*) from episodes where agent = 'expert' and mode = 'dart'")[0][0] > 0
    )
    dep = _q(db, "select count(*), sum(f.model_version_id = 1), sum(f.p_to is not null), "
                 "sum(f.a_mobc is not null), min(e.budget is null) from frames f join episodes e "
                 "on e.id = f.episode_id where e.supervisor = 'sim:experienced'")  # fmt: skip
    n, with_version, with_p_to, with_prop, no_budget = dep[0]
    assert n > 0 and with_version == n and with_p_to == n and with_prop == n and no_budget == 1
    assert r["new_intervention_frames"] >= 1 and r["deployment_negatives"] > 0
    # The candidate was validated against pi_opt and promoted or rejected, as recorded (the
    # rule itself, on both sides, is tests/server/test_promotion.py's).
    status = _q(db, f"select status from model_versions where id = {r['candidate']}")[0][0]
    assert status == ("active" if r["promoted"] else "rejected")
    assert r["val_ds"] is not None and r["val_ds_opt"] is not None
    rounds = _q(db, "select id, status, trigger, model_version_id from training_rounds "
                    "order by id")  # fmt: skip
    assert rounds[-1][1:] == ("finished", "capacity", r["candidate"])
    # A round whose process died (a running row with a dead owner) is marked failed at the
    # next start, never served, and the loop goes on after the last finished round.
    with sqlite3.connect(db) as c:
        c.execute(
            "insert into training_rounds (status, owner, trigger, dataset_snapshot, metrics, "
            "created_at) values ('running', 'nohost-xyz:1:1', 'capacity', '{}', '{}', "
            "'2026-01-01 00:00:00')"
        )
    # (another host's rows are left alone: make it this host's, with a dead pid)
    import socket

    with sqlite3.connect(db) as c:
        c.execute(
            "update training_rounds set owner = ? where owner = 'nohost-xyz:1:1'",
            (f"{socket.gethostname()}:999999999:1",),
        )
    active_before = _q(db, "select id from model_versions where status = 'active'")
    p = run_cli("rounds", "--rounds", "2", *common)
    rows2 = json.loads(p.stdout)
    assert [x["round"] for x in rows2] == [2]
    assert "resuming: 1 round(s)" in p.stderr
    orphan = _q(db, "select status, error from training_rounds where owner like '%:999999999:1'")
    assert orphan[0][0] == "failed" and "mid-round" in orphan[0][1]
    active = _q(db, "select id from model_versions where status = 'active'")
    assert active == ([(rows2[0]["candidate"],)] if rows2[0]["promoted"] else active_before)
    p = run_cli("rounds", "--rounds", "2", *common)
    assert json.loads(p.stdout) == []


@pytest.mark.slow
def test_collection_budget_is_shared_by_all_workers(tmp_path):
    """Unlimited, four supervised tiny routes need more intervention frames than the budget;
    with --budget N over two workers they get exactly N in all, and each episode records N."""
    suite = "tiny-00,tiny-01,tiny-02,tiny-03"
    free = str(tmp_path / "free.db")
    run_cli("collect", "--agent", "weak", "--supervisor", "experienced", "--suite", suite,
            "--workers", "2", "--no-images", "--db", free)  # fmt: skip
    need = _q(free, "select count(*) from frames where intervention != 'none'")[0][0]
    budget = need // 3
    assert budget >= 5
    capped = str(tmp_path / "capped.db")
    p = run_cli("collect", "--agent", "weak", "--supervisor", "experienced", "--suite", suite,
                "--workers", "2", "--no-images", "--budget", str(budget), "--db", capped)  # fmt: skip
    got = _q(capped, "select count(*) from frames where intervention != 'none'")[0][0]
    assert got == budget and f"of a budget of {budget}" in p.stdout
    assert _q(capped, "select distinct budget from episodes") == [(budget,)]
    p = run_cli("collect", "--agent", "weak", "--suite", suite, "--budget", "5", "--db",
                str(tmp_path / "x.db"), check=False)  # fmt: skip
    assert p.returncode == 2 and "--supervisor" in p.stderr
