"""Stopping long jobs: real `hilobc` processes, real signals, real worker pools.

Each test starts the command in its own session (process group), so "no process left behind"
is checked on the whole group, workers included.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.reaper import spawn

pytestmark = pytest.mark.process  # signals to real hilobc processes and their workers

ROOT = Path(__file__).resolve().parents[2]


def _start(*args: str) -> subprocess.Popen:
    """``hilobc args`` in its own process group (the session's reaper stops it if left)."""
    return spawn(
        [sys.executable, "-m", "hilobc", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait_group_gone(pgid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not _group_alive(pgid):
            return True
        time.sleep(0.1)
    return False


def _q(db: Path, sql: str) -> list[tuple]:
    con = sqlite3.connect(db)
    try:
        return con.execute(sql).fetchall()
    except sqlite3.OperationalError:  # the schema is not there yet
        return []
    finally:
        con.close()


def _wait_frames(db: Path, n: int, p: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert p.poll() is None, p.stderr.read()
        if db.exists() and (_q(db, "select count(*) from frames") or [(0,)])[0][0] >= n:
            return
        time.sleep(0.2)
    raise AssertionError("no frames were committed in time")


def _collect(db: Path) -> subprocess.Popen:
    # short routes take 5-20 s each: a signal always finds both workers mid-episode.
    return _start(
        "collect", "--suite", "short", "--agent", "weak", "--db", str(db), "--workers", "2"
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_collect_workers_abort_their_episodes(tmp_path, sig):
    db = tmp_path / "c.db"
    p = _collect(db)
    _wait_frames(db, 200, p)
    if sig == signal.SIGINT:
        os.killpg(p.pid, sig)  # Ctrl-C reaches the whole foreground group, workers too
    else:
        p.send_signal(sig)  # SIGTERM to the command alone
    t0 = time.monotonic()
    out, err = p.communicate(timeout=30)
    took = time.monotonic() - t0
    assert p.returncode == 128 + sig, err
    assert took < 10, f"took {took:.1f} s to stop"
    assert "Traceback" not in err, err
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("hilobc")]
    assert lines == [lines[0]] and f"stopped by {signal.Signals(sig).name}" in lines[0]
    assert _wait_group_gone(p.pid, 5), "a worker outlived its command"
    eps = _q(db, "select status, ds, ended_at, id from episodes")
    assert eps and not [e for e in eps if e[0] == "running"], eps
    aborted = [e for e in eps if e[0] == "aborted"]
    assert aborted and all(e[1] is None and e[2] is not None for e in aborted), eps
    # The aborted episodes' committed frames are kept.
    ids = ",".join(str(e[3]) for e in aborted)
    assert _q(db, f"select count(*) from frames where episode_id in ({ids})")[0][0] > 0
    # Nothing was started after the stop: at most one episode per worker was cut short.
    assert len(aborted) <= 2


def test_workers_exit_when_the_parent_is_killed(tmp_path):
    db = tmp_path / "k.db"
    p = _collect(db)
    _wait_frames(db, 200, p)
    p.kill()
    p.wait()
    t_kill = time.monotonic()
    assert _wait_group_gone(p.pid, 25), "workers kept running after their parent died"
    assert time.monotonic() - t_kill < 25
    n_eps = len(_q(db, "select id from episodes"))
    time.sleep(1.0)
    assert len(_q(db, "select id from episodes")) == n_eps, "episodes started after the kill"
    statuses = [e[0] for e in _q(db, "select status from episodes")]
    assert "running" not in statuses and "aborted" in statuses, statuses


def test_train_interrupted_marks_the_round_aborted(tmp_path):
    from tests.server.helpers import run_cli

    db = tmp_path / "t.db"
    run_cli("collect", "--suite", "tiny-01,tiny-03", "--agent", "expert", "--db", str(db))
    p = _start(
        "pretrain", "--db", str(db), "--epochs", "50", "--out", str(tmp_path / "m"),
        "--workers", "0",
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not _q(db, "select id from training_rounds where status = 'running'"):
        assert time.monotonic() < deadline and p.poll() is None, p.stderr.read()
        time.sleep(0.2)
    time.sleep(2.0)  # inside train_round
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err, err[-2000:]
    assert _q(db, "select status from training_rounds") == [("aborted",)]


def test_recovery_marks_rows_of_dead_owners_aborted(tmp_path):
    from sqlalchemy import select

    from storage.engine import write_transaction
    from storage.lifecycle import owner_token
    from storage.models import Episode, TrainingRound
    from storage.schema import open_database

    url = f"sqlite:///{tmp_path / 'r.db'}"
    engine = open_database(url)
    dead = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    dead_token = owner_token(dead.pid)
    dead.kill()
    dead.wait()

    def add(s):
        s.add(
            Episode(
                route="tiny-00", agent="weak", mode="headless", status="running", owner=dead_token
            )
        )
        s.add(
            Episode(
                route="tiny-01",
                agent="weak",
                mode="headless",
                status="running",
                owner=owner_token(),
            )
        )
        s.add(TrainingRound(trigger="request", status="running", owner=dead_token))

    write_transaction(engine, add)
    engine = open_database(url)  # the next start
    with engine.connect() as c:
        eps = c.execute(
            select(Episode.route, Episode.status, Episode.ended_at).order_by(Episode.id)
        ).all()
        rounds = c.execute(select(TrainingRound.status, TrainingRound.error)).all()
    assert eps[0][:2] == ("tiny-00", "aborted") and eps[0][2] is not None
    assert eps[1][:2] == ("tiny-01", "running")  # its owner (this process) is alive
    assert rounds[0][0] == "failed" and "ended mid-round" in rounds[0][1]
