"""Retention of camera views (issue "guard" 11): what is cleared and what never is, and D_EH
never refers to a frame whose views were cleared (every sample of it still loads)."""

import shutil
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import func, select

from storage import retention
from storage.datasets import d_dep, d_eh, d_ia, d_init
from storage.engine import make_engine, write_transaction
from storage.migrate import upgrade
from storage.models import Frame, TrainingRound
from storage.retention import prune_views
from tests.conftest import drop_pg_database, need_pg, pg_database
from trainer.dataset import FrameWindowDataset
from workflow.recording import record_route

LATER = datetime.now(UTC) + timedelta(hours=3)


def _record(url: str) -> None:
    e = make_engine(url)
    upgrade(e)
    record_route(e, "tiny-01", "expert", cameras=True)  # D_Init
    record_route(e, "tiny-02", "weak", supervisor="experienced", cameras=True)
    record_route(e, "tiny-03", "weak", cameras=True)  # unsupervised: in no training set
    e.dispose()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The three drives recorded once per database kind (the drives are deterministic); each
    test gets its own copy, since the tests prune."""
    made: dict[str, str] = {}

    def get(kind: str) -> str:
        if kind not in made:
            if kind == "postgresql":
                url = pg_database()
            else:
                url = f"sqlite:///{tmp_path_factory.mktemp('retention') / 'r.db'}"
            try:
                _record(url)
            except BaseException:  # a half-recorded database must not serve the next test
                if kind == "postgresql":
                    drop_pg_database(url)
                raise
            made[kind] = url
        return made[kind]

    yield get
    if "postgresql" in made:
        drop_pg_database(made["postgresql"])


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path, monkeypatch, recorded):
    # The smallest context allowed (the negative margin and a window), so that the short
    # supervised drive has frames far from any takeover.
    monkeypatch.setattr(retention, "KEEP_CONTEXT", 61)
    if request.param == "postgresql":
        need_pg()
        url = pg_database(template=recorded("postgresql"))
        request.addfinalizer(lambda: drop_pg_database(url))
    else:
        src = recorded("sqlite").removeprefix("sqlite:///")
        shutil.copyfile(src, tmp_path / "r.db")
        url = f"sqlite:///{tmp_path / 'r.db'}"
    e = make_engine(url)
    request.addfinalizer(e.dispose)
    return url, e


def views(e) -> dict[int, bool]:
    with e.connect() as c:
        return {i: v for i, v in c.execute(select(Frame.id, Frame.img_left.is_not(None)))}


def test_prune_keeps_what_training_needs_and_d_eh_still_loads(db):
    url, e = db
    before = views(e)
    assert all(before.values())
    ia = d_ia(e)
    dep0, ups0 = d_dep(e)
    r = prune_views(e, keep_hours=1.0, now=LATER)
    after = views(e)
    cleared = {i for i, v in after.items() if not v}
    assert r.frames == len(cleared) > 0 and r.bytes > 0 and r.episodes == 2
    assert not cleared & {x[0] for x in d_init(e)}  # D_Init keeps every view
    assert not cleared & {x[0] for x in ia}  # every correction keeps its views
    # ... and so do the frames around it (the lead-ups, their windows, the margin).
    by_ep: dict[int, set[int]] = {}
    for _, ep, idx, _, _ in ia:
        by_ep.setdefault(ep, set()).add(idx)
    with e.connect() as c:
        rows = c.execute(select(Frame.id, Frame.episode_id, Frame.index)).all()
    near = {fid for fid, ep, idx in rows
            if any(abs(idx - k) <= 61 for k in by_ep.get(ep, ()))}  # fmt: skip
    assert not cleared & near
    assert {x[0] for x in d_ia(e)} == {x[0] for x in ia}
    dep, ups = d_dep(e)
    assert ups == ups0 and 0 < len(dep) < len(dep0)  # negatives over cleared windows left out
    # Every D_EH sample loads: its window never reaches a frame without views.
    refs = d_eh(e)
    ds = FrameWindowDataset(url, refs, 4)
    for i in range(len(ds)):
        ds[i]
    again = prune_views(e, keep_hours=1.0, now=LATER)
    assert again.frames == 0  # nothing left to clear


def test_recent_episodes_a_running_round_and_a_dry_run_clear_nothing(db):
    _, e = db
    assert prune_views(e, keep_hours=5.0, now=LATER).frames == 0  # ended < 5 h before
    dry = prune_views(e, keep_hours=1.0, now=LATER, dry_run=True)
    assert dry.frames > 0 and all(views(e).values())

    def queue(s):
        s.add(TrainingRound(status="queued", trigger="request"))

    write_transaction(e, queue)
    r = prune_views(e, keep_hours=1.0, now=LATER)
    assert r.frames == 0 and "queued or running" in r.skipped and all(views(e).values())
    with pytest.raises(ValueError):
        prune_views(e, keep_hours=float("nan"))


def test_the_cli_reports_and_refuses(db, capsys):
    from tests.server.helpers import cli

    url, e = db
    p = cli(capsys, "db", "prune-views", "--keep-hours", "0", "--dry-run", "--db", url)
    assert "would clear the views of" in p.stdout
    with e.connect() as c:
        assert c.scalar(select(func.count()).where(Frame.img_left.is_(None))) == 0
    p = cli(capsys, "db", "prune-views", "--db", url, check=False)
    assert p.returncode == 2 and "--keep-hours" in p.stderr
