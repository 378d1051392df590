"""Storage fault tests with real processes: SIGKILL mid-episode, and writer/trainer contention."""

import os
import signal
import subprocess
import sys
import time

import pytest
from sqlalchemy import func, select

from storage.engine import make_engine
from storage.migrate import upgrade
from storage.models import Frame
from tests.reaper import spawn

pytestmark = pytest.mark.process  # writers and trainers as real processes, SIGKILLed

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _proc(role: str, url: str, seconds: float) -> subprocess.Popen:
    return spawn(
        [sys.executable, "-m", "tests.storage.procs", role, url, str(seconds)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_sigkill_mid_episode_loses_no_committed_frame(url):
    engine = make_engine(url)
    upgrade(engine)
    rng = __import__("random").Random(0)
    for attempt in range(20):
        p = _proc("writer", url, 60.0)
        committed: dict[int, int] = {}
        t_kill = time.monotonic() + rng.uniform(0.3, 1.2)
        while time.monotonic() < t_kill or not committed:
            line = p.stdout.readline()
            if not line:
                break
            if line.startswith("committed"):
                _, ep, n = line.split()
                committed[int(ep)] = int(n)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        assert committed, f"attempt {attempt}: writer reported nothing ({p.stderr.read()})"
        ((ep, n),) = committed.items()
        with engine.connect() as c:
            got = c.execute(
                select(func.count()).select_from(Frame).where(Frame.episode_id == ep)
            ).scalar_one()
            assert got >= n, f"attempt {attempt}: {n} frames were committed, {got} survived"
            if engine.dialect.name == "sqlite":
                assert c.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
            else:  # every committed frame row is readable and well-formed
                assert (
                    c.execute(
                        select(func.count()).select_from(Frame).where(Frame.a_exec.is_(None))
                    ).scalar_one()
                    == 0
                )


@pytest.mark.slow
def test_writer_and_trainer_contend_30s_without_lock_errors(url):
    upgrade(make_engine(url))
    w = _proc("writer", url, 30.0)
    t = _proc("trainer", url, 30.0)
    out_w, err_w = w.communicate(timeout=120)
    out_t, err_t = t.communicate(timeout=120)
    assert w.returncode == 0, err_w
    assert t.returncode == 0, err_t
    assert "database is locked" not in err_w + err_t
    last_w = out_w.strip().splitlines()[-1]
    last_t = out_t.strip().splitlines()[-1]
    assert last_w.startswith("done") and last_t.startswith("done")
    assert "locked=0" in last_t, last_t
    assert "locked=0" in last_w, last_w  # the writer never failed a commit either
    rounds = int(last_t.split("rounds=")[1].split()[0])
    assert rounds > 100
    frames = sum(1 for ln in out_w.splitlines() if ln.startswith("committed"))
    assert frames > 50
