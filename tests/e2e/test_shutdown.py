"""`hilobc serve` with its trainer busy on an evaluation (issue "guard" 10): SIGTERM or SIGINT
ends the server and its trainer child within 3 s, and a SIGKILLed server's child stops by
itself; in each case the evaluation is recorded as aborted, never left running or scored."""

import os
import signal
import sqlite3
import time

import httpx
import pytest

from tests.e2e.test_serve import serve, stop

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
LONG = {"suite": "s5/long-00,s5/long-01", "agent": "expert", "model": None}


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError, IndexError):
                pass
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_the_trainer_child_ends_with_the_server(tmp_path, sig):
    db = tmp_path / "live.db"
    p, url = serve(db, "--trainer", "inprocess")
    try:
        eid = httpx.post(f"{url}/api/evaluations", json=LONG, timeout=10).json()["id"]
        t0 = time.monotonic()
        while httpx.get(f"{url}/api/evaluations/{eid}", timeout=5).json()["status"] != "running":
            assert time.monotonic() - t0 < 60, "the trainer never took the evaluation"
            time.sleep(0.2)
        time.sleep(1.0)
        kids = children(p.pid)
        assert kids, "no trainer child"
        t0 = time.monotonic()
        p.send_signal(sig)
        p.wait(30)
        exited = time.monotonic() - t0
        while any(alive(k) for k in kids):
            assert time.monotonic() - t0 < 30, "the trainer child outlived the server"
            time.sleep(0.05)
        gone = time.monotonic() - t0
    finally:
        stop(p)
    if sig != signal.SIGKILL:  # SIGINT: Ctrl-C in the terminal that runs `make run`
        assert exited <= 3.0 and gone <= 3.0, (exited, gone)
    else:
        assert gone <= 5.0, gone  # it notices the orphaning (0.2 s) and stops its episode
    with sqlite3.connect(db) as c:
        st, err = c.execute("select status, error from evaluations where id = ?", (eid,)).fetchone()
    assert st == "aborted" and err == "the trainer stopped", (st, err)


def test_the_trainer_child_validates_two_routes_at_a_time(tmp_path):
    """The served model's validation (the server's prevalidation, issue "cockpit" 4) in the
    in-process trainer with two validation workers: the child runs a pool of its own (a
    daemonic child could not: "daemonic processes are not allowed to have children")."""
    db = tmp_path / "live.db"
    env = {"HILOBC_ROUND_SCALE": "ci", "HILOBC_ROUND_PREVALIDATE": "true",
           "HILOBC_ROUND_VALIDATION_WORKERS": "2"}  # fmt: skip
    p, url = serve(db, "--trainer", "inprocess", env=env)
    try:
        t0 = time.monotonic()
        while True:
            evs = httpx.get(f"{url}/api/evaluations", timeout=5).json()["evaluations"]
            if evs and evs[0]["status"] not in ("queued", "running"):
                break
            assert time.monotonic() - t0 < 240, evs
            time.sleep(1.0)
        (ev,) = evs
        assert ev["suite"] == "validation" and ev["status"] == "finished", ev
        assert sorted(r["route"] for r in ev["routes"]) == ["s4/tiny-00", "s4/tiny-01"], ev
        assert all(0.0 <= r["ds"] <= 100.0 for r in ev["routes"]), ev
    finally:
        stop(p)
    # Its log is lines, not one line of progress bars (tqdm's carriage returns, off in a log).
    log = (db.parent / f"serve-{url.rsplit(':', 1)[1]}.log").read_text()
    assert "validate pi_opt" not in log and "\r" not in log, log[-500:]
    with sqlite3.connect(db) as c:
        (metrics,) = c.execute("select metrics from model_versions where id = 1").fetchone()
    assert '"val:weak:ci"' in metrics, metrics[:500]
