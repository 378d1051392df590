"""`hilobc serve` as a real process: start-up errors, SIGKILL mid-episode and restart (no
committed frame lost, the episode marked aborted), a trainer killed mid-round (the round is
failed, the served model untouched), a round that trains, validates and is recorded."""

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.reaper import spawn

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(
    db: Path, *args: str, env: dict | None = None, ui: bool = False
) -> tuple[subprocess.Popen, str]:
    port = free_port()
    cmd = [sys.executable, "-m", "hilobc", "serve", "--db", str(db), "--port", str(port),
           *([] if ui else ["--no-ui"]), "--route", "tiny-00", "--route", "tiny-01", *args]  # fmt: skip
    # No prevalidation unless a test asks: its background drives would load the other tests.
    e = {**os.environ, "HILOBC_MODELS_DIR": str(db.parent / "models"),
         "HILOBC_ROUND_PREVALIDATE": "false", **(env or {})}  # fmt: skip
    # Output to a file, not a pipe: an unread pipe fills up and blocks the server.
    log = open(db.parent / f"serve-{port}.log", "w")  # noqa: SIM115
    # Its own process group, stopped by the session's reaper if the test cannot (tests/reaper.py).
    p = spawn(cmd, cwd=ROOT, env=e, stdout=log, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while True:
        if p.poll() is not None:
            text = (db.parent / f"serve-{port}.log").read_text()
            raise AssertionError(f"serve exited {p.returncode}: {text[-2000:]}")
        try:
            if httpx.get(f"{url}/api/session", timeout=1).json()["state"] == "running":
                return p, url
        except (httpx.HTTPError, KeyError, ValueError):
            pass
        if time.monotonic() - t0 > 90:
            p.kill()
            raise AssertionError("serve did not come up in 90 s")
        time.sleep(0.3)


def stop(p: subprocess.Popen, timeout: float = 60.0) -> None:
    """SIGINT (a clean stop), and SIGKILL if it does not end: never leave a server behind."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
        raise


def wait_for(cond, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.2)


def q(db: Path, sql: str) -> list:
    c = sqlite3.connect(db)
    try:
        return c.execute(sql).fetchall()
    finally:
        c.close()


def test_startup_errors(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        p = subprocess.run(
            [sys.executable, "-m", "hilobc", "serve", "--db", str(tmp_path / "x.db"),
             "--port", str(taken), "--no-ui"],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    assert p.returncode == 2 and f"port {taken}" in p.stderr and "taken" in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "hilobc", "serve", "--db", "postgresql://nobody@127.0.0.1:1/x",
         "--port", str(free_port()), "--no-ui"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2 and "Connection refused" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "hilobc", "serve", "--route", "nowhere-00", "--no-ui"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2 and "nowhere-00" in p.stderr


def _damage(db: Path) -> None:
    """A database with many pages, whose middle pages are then overwritten with garbage."""
    import random

    from storage.schema import open_database

    open_database(f"sqlite:///{db}").dispose()
    con = sqlite3.connect(db)
    con.execute("PRAGMA journal_mode=DELETE")  # one file, no WAL beside it
    con.execute("create table filler (i integer primary key, t text)")
    con.executemany("insert into filler (t) values (?)", [("x" * 500,) for _ in range(2000)])
    con.commit()
    con.close()
    raw = bytearray(db.read_bytes())
    page = 4096
    rnd = random.Random(0)
    for k in range(len(raw) // page // 3, len(raw) // page // 2):
        raw[k * page + 100 : (k + 1) * page] = bytes(rnd.randrange(256) for _ in range(page - 100))
    db.write_bytes(bytes(raw))


def test_a_damaged_database_is_refused_at_start(tmp_path):
    """Issue "guard" 9: with corrupt pages in the middle the server started "ok", then gave a
    500 on an episode read. Now ``serve`` refuses in one line (exit 2), before anything runs."""
    db = tmp_path / "bad.db"
    _damage(db)
    p = subprocess.run(
        [sys.executable, "-m", "hilobc", "serve", "--db", str(db), "--port", str(free_port()),
         "--no-ui", "--trainer", "off"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr[-1000:]
    assert "is damaged" in p.stderr and ".recover" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.slow
def test_sigkill_mid_episode_loses_no_committed_frame(tmp_path):
    db = tmp_path / "live.db"
    p, url = serve(db, "--trainer", "off")
    try:
        wait_for(lambda: q(db, "select count(*) from frames")[0][0] >= 60)
        httpx.post(f"{url}/api/control/takeover")
        time.sleep(1.0)
        # What the server acknowledged, in its own words, right before the kill: the frames
        # the loop produced less those its recorder still holds (stats reads the step count
        # first, so a frame produced in between only lowers the figure; one frame may be
        # counted and not yet handed to the recorder: the - 1 below).
        st = httpx.get(f"{url}/api/session/stats").json()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    acked = st["steps"] - st["recorder_depth"] - 1
    assert acked >= 60 and st["recorder_depth"] <= 30, st  # the recorder kept up with the loop
    after_kill = q(db, "select count(*) from frames")[0][0]
    assert after_kill >= acked, (after_kill, st)  # every acknowledged frame survived the kill
    # ... and the frames are the loop's, one per frame index, with nothing missing before
    n, lo, hi = q(db, 'select count(distinct "index"), min("index"), max("index") from frames')[0]
    assert n == after_kill and lo == 0 and hi == after_kill - 1
    assert q(db, "select status from episodes") == [("running",)]
    p, url = serve(db, "--trainer", "off")
    try:
        eps = q(db, "select id, status from episodes order by id")
        assert eps[0] == (1, "aborted") and eps[1][1] == "running"
        assert q(db, "select count(*) from frames where episode_id = 1")[0][0] == after_kill
        # The takeover before the kill, and the deadman stop that followed (no input came),
        # were stored with their frames.
        ev = q(db, "select event, frame from supervision_events where episode_id = 1")
        assert [e for e, _ in ev] == ["takeover", "deadman"] and ev[1][1] > ev[0][1]
    finally:
        stop(p)
    assert q(db, "select status, failure from episodes where id = 2") == [
        ("aborted", "server stopped")
    ]


@pytest.mark.slow
def test_trainer_rounds_in_the_live_server(tmp_path):
    """A requested round trains and is recorded; a trainer killed mid-round fails its round,
    the served model stays, and a new trainer takes the next one. The rounds take the
    server's HILOBC_ROUND_* options: heads-only on cached tokens, validated and shipped with
    the steer-only gate."""
    db = tmp_path / "live.db"
    env = {"HILOBC_ROUND_SCALE": "ci", "HILOBC_EPISODE_FRAMES": "45", "HILOBC_AUTO_ROUNDS": "false",
           "HILOBC_ROUND_FREEZE_TRUNK": "true", "HILOBC_ROUND_FUSION": "gate",
           "HILOBC_ROUND_STEER_ONLY": "true"}  # fmt: skip
    p, url = serve(db, env=env)
    try:
        # Two short live episodes: D_EH needs two for its split by episode.
        wait_for(
            lambda: q(db, "select count(*) from episodes where status = 'finished'")[0][0] >= 2
        )
        r = httpx.post(f"{url}/api/training/rounds")
        assert r.status_code == 202
        rid = r.json()["id"]
        wait_for(lambda: httpx.get(f"{url}/api/training/rounds/{rid}").json()["status"] == "running",
                 120)  # fmt: skip
        pid = httpx.get(f"{url}/health").json()["trainer"]["pid"]
        os.kill(pid, signal.SIGKILL)
        wait_for(lambda: httpx.get(f"{url}/api/training/rounds/{rid}").json()["status"] == "failed",
                 30)  # fmt: skip
        assert httpx.get(f"{url}/api/session").json()["model_version"] == 1
        wait_for(lambda: httpx.get(f"{url}/health").json()["trainer"]["alive"], 60)
        assert httpx.get(f"{url}/health").json()["trainer"]["restarts"] == 1
        # The next round runs to its end: trained, validated against pi_opt, recorded.
        rid2 = httpx.post(f"{url}/api/training/rounds").json()["id"]
        seen: list[dict] = []

        def ended() -> bool:
            seen.append(httpx.get(f"{url}/api/training/rounds/{rid2}").json())
            return seen[-1]["status"] in ("finished", "failed")

        wait_for(ended, 400)
        got = seen[-1]
        assert got["status"] == "finished", got["error"]
        # It could be followed: elapsed time while it ran, per-route validation progress.
        running = [r for r in seen if r["status"] == "running" and r["elapsed_s"] is not None]
        assert running and all(r["elapsed_s"] >= 0 for r in running)
        val = [r["progress"] for r in running if r["phase"] == "validating"]
        assert val and val[-1]["routes_total"] >= 2, val
        pr = got["progress"]
        assert pr["routes_done"] == pr["routes_total"] and pr["route_s"] > 0, pr
        assert got["elapsed_s"] > 0 and got["eta_s"] is None
        s = got["summary"]
        assert s["candidate"] >= 2 and s["parent"] == 1 and isinstance(s["promoted"], bool)
        assert got["losses"] and got["phase"] == "done"
        models = httpx.get(f"{url}/api/models").json()
        cand = next(m for m in models["models"] if m["id"] == s["candidate"])
        assert cand["status"] == ("active" if s["promoted"] else "rejected")
        path = q(db, f"select checkpoint_path from model_versions where id = {s['candidate']}")
        man = json.loads(Path(path[0][0]).with_suffix(".json").read_text())
        assert man["fusion"]["mode"] == "gate" and man["fusion"]["steer_only"] is True, man
        assert man["metrics"]["freeze_trunk"] is True and "calibration" in man
        if s["promoted"]:  # the watcher swaps it in
            wait_for(
                lambda: httpx.get(f"{url}/api/session").json()["model_version"] == s["candidate"]
            )
    finally:
        stop(p)


@pytest.mark.slow
def test_a_bayes_round_and_the_robot_gate_in_the_live_server(tmp_path):
    """HILOBC_ROUND_MODE=bayes: a requested round is the SGVB update of pi_opt; its candidate
    carries a posterior and, activated, serves a per-frame uncertainty, which the robot gate
    (HILOBC_GATE_UNCERTAINTY, set low here) turns into a takeover alert."""
    db = tmp_path / "live.db"
    env = {"HILOBC_ROUND_SCALE": "ci", "HILOBC_EPISODE_FRAMES": "60", "HILOBC_AUTO_ROUNDS": "false",
           "HILOBC_ROUND_MODE": "bayes", "HILOBC_GATE_UNCERTAINTY": "0.0001"}  # fmt: skip
    p, url = serve(db, env=env)
    try:
        s = httpx.get(f"{url}/api/session").json()
        assert s["uncertainty"] is None and s["request"] is None  # pi_0 has no posterior
        assert any("no posterior" in w for w in httpx.get(f"{url}/health").json()["warnings"])

        def prompted_episodes() -> int:  # "slow down" runs >= 3 s: demonstrations for the VAE
            if httpx.get(f"{url}/api/session").json()["mode"] == "autonomous":
                httpx.post(f"{url}/api/control/prompt", json={"text": "slow down"})
            return q(db, "select count(distinct e.id) from episodes e join frames f on "
                         "f.episode_id = e.id where e.status = 'finished' and "
                         "f.intervention = 'prompt'")[0][0]  # fmt: skip

        wait_for(lambda: prompted_episodes() >= 3, 90)
        rid = httpx.post(f"{url}/api/training/rounds").json()["id"]
        wait_for(lambda: httpx.get(f"{url}/api/training/rounds/{rid}").json()["status"]
                 in ("finished", "failed"), 300)  # fmt: skip
        got = httpx.get(f"{url}/api/training/rounds/{rid}").json()
        assert got["status"] == "finished", got["error"]
        cand = got["summary"]["candidate"]
        ckpt = Path(q(db, f"select checkpoint_path from model_versions where id = {cand}")[0][0])
        assert ckpt.with_suffix(".posterior.safetensors").is_file()
        # Promoted or (on the CI scale's few routes, likely) rejected: served either way.
        r = httpx.post(f"{url}/api/models/{cand}/activate", params={"force": "true"})
        assert r.status_code == 200, r.text
        wait_for(lambda: httpx.get(f"{url}/api/session").json()["model_version"] == cand)
        wait_for(lambda: (httpx.get(f"{url}/api/session").json()["uncertainty"] or 0) > 0)
        wait_for(lambda: httpx.get(f"{url}/api/session").json()["request"] == "uncertainty")
        s = httpx.get(f"{url}/api/session").json()
        assert s["alert"] and s["mode"] in ("takeover_requested", "prompt")
        assert httpx.get(f"{url}/health").json()["warnings"] == []
    finally:
        stop(p)


def test_a_refused_control_socket_gets_its_close_code_over_the_wire(tmp_path):
    """A real client (not the TestClient, which reports any early close as its code) sees the
    refusals the teleop page and the README name: 4403 for a foreign origin, 4401 without the
    configured token; with the token it is served."""
    import asyncio

    import websockets

    db = tmp_path / "live.db"
    p, url = serve(db, "--trainer", "off", env={"HILOBC_API_TOKEN": "s3cret"})
    ws_url = url.replace("http://", "ws://") + "/api/control/ws"

    async def close_code(**kw) -> tuple[int | None, str]:
        async with websockets.connect(ws_url, open_timeout=10, **kw) as ws:
            try:
                await asyncio.wait_for(ws.recv(), 10)
            except websockets.ConnectionClosed as e:
                return e.rcvd.code if e.rcvd else None, e.rcvd.reason if e.rcvd else ""
            return None, "served"

    try:
        code, why = asyncio.run(close_code(origin="http://evil.example"))
        assert code == 4403 and "origin" in why, (code, why)
        code, why = asyncio.run(close_code())
        assert code == 4401 and "token" in why, (code, why)
        assert asyncio.run(close_code(additional_headers={"Authorization": "Bearer s3cret"})) == (
            None, "served")  # fmt: skip
    finally:
        stop(p)
