"""Rollouts fanned out as Ray tasks (issue "deploy"): ``evaluate`` and ``collect_routes`` with
``backend="ray"`` on a local Ray (``ray.init(num_cpus=2)``) give the local backend's results
route for route on the same seeds (a collection on SQLite and on PostgreSQL); a failing task
is one ``JobError`` naming its job. Skipped, with the reason, where the ray extra is not
installed (CI installs it and requires it)."""

from __future__ import annotations

import pytest

from sim.jobs import JobError, run_ray
from tests.conftest import drop_pg_database, need_ray, pg_database

pytestmark = pytest.mark.process
ROUTES = ["tiny-00", "tiny-02", "s7/tiny-01"]


@pytest.fixture(scope="module")
def ray_local():
    ray = need_ray()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    yield ray
    ray.shutdown()


def _key(r: dict) -> tuple:
    return (r["route"], r["ds"], r["rc"], r["is"], r.get("frames"),
            tuple(sorted((i["type"], i["frame"]) for i in r.get("infractions", ()))))  # fmt: skip


def test_evaluate_on_ray_matches_local(ray_local, monkeypatch):
    import sim.jobs
    from sim.hil.evaluate import evaluate

    calls = []
    real = sim.jobs.run_ray
    monkeypatch.setattr(sim.jobs, "run_ray", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    local = evaluate(ROUTES, "weak", seed=3, workers=2, supervisor="experienced")
    assert calls == []
    remote = evaluate(ROUTES, "weak", seed=3, workers=2, supervisor="experienced",
                      backend="ray")  # fmt: skip
    assert len(calls) == 1 and len(calls[0]) == len(ROUTES)  # the routes went to Ray
    assert [r["route"] for r in remote["routes"]] == ROUTES
    assert [_key(r) for r in remote["routes"]] == [_key(r) for r in local["routes"]]
    assert remote["groups"] == local["groups"]


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_collect_on_ray_writes_what_local_writes(ray_local, tmp_path, kind):
    """Each Ray task writes its episode to the database URL itself: on SQLite here, and on
    PostgreSQL, which a cluster needs (docs/deploy.md)."""
    from sqlalchemy import text

    from storage.schema import open_database
    from workflow.recording import collect_routes

    counts, urls = [], []
    try:
        for backend in ("local", "ray"):
            url = pg_database() if kind == "postgresql" else f"sqlite:///{tmp_path / backend}.db"
            urls.append(url)
            open_database(url).dispose()
            res = collect_routes(url, ROUTES[:2], "weak", {}, None, "experienced", seed=5,
                                 workers=2, cameras=False, backend=backend)  # fmt: skip
            engine = open_database(url, create=False)
            try:
                with engine.connect() as con:
                    rows = con.execute(text(
                        "select route, count(*) from episodes join frames on "
                        "frames.episode_id = episodes.id group by route order by route"
                    )).all()  # fmt: skip
            finally:
                engine.dispose()
            counts.append((
                sorted((r["route"], r["frames_written"], r["interventions"]["frames"]) for r in res),
                [tuple(r) for r in rows],
            ))  # fmt: skip
    finally:
        if kind == "postgresql":
            for url in urls:
                drop_pg_database(url)
    assert counts[0] == counts[1] and counts[0][1], counts


def _where(job: int) -> tuple[int, str | None]:
    import os

    import ray

    return os.getpid(), ray.get_runtime_context().get_task_id()


def test_jobs_run_as_ray_tasks_in_other_processes(ray_local):
    import os

    out = run_ray(_where, [1, 2, 3], workers=2)
    assert len(out) == 3 and all(pid != os.getpid() and task for pid, task in out)


def _boom(job: str) -> str:
    raise RuntimeError(f"no route {job}")


def test_a_failing_task_is_one_clear_error(ray_local):
    with pytest.raises(JobError, match=r"tiny-99: RuntimeError: no route tiny-99"):
        run_ray(_boom, ["tiny-99"], workers=1)


def test_a_shared_budget_is_refused_on_ray(ray_local):
    from sim.jobs import SharedCounter

    with pytest.raises(JobError, match="local backend only"):
        run_ray(_boom, ["x"], workers=1, counters={"budget": SharedCounter(5)})
