"""The lab deployment as processes (issue "deploy"), with no Docker engine: a real PostgreSQL,
then docker-compose.yml's services (`migrate`, `server`, `trainer`) started as separate
``hilobc`` processes with exactly the environment compose gives them. That environment is read
from ``docker-compose config`` (compose's own resolution of the file against an env file made
from ``.env.example``), not copied. The test replaces only what names a container's world:
the database URL (``db:5432`` is the test's server), the models volume (a shared directory),
and the bind address and port; it adds a few settings compose leaves at their defaults (a
short playlist, short episodes, no capacity rounds, a 6 s lease), and checks that none of them
overrides a key compose sets.

* **One station:** migrations run once (the second run finds them done); a supervisor's
  takeover and input over the WebSocket are recorded as intervention frames; a round requested
  over REST is claimed by the external trainer; killing the trainer mid-round fails the round
  and leaves the served model alone; a restarted trainer runs the next round to its end
  (trained, validated, decided: the decision is the paired rule on the validation figures it
  recorded, and the registry marks the candidate active or rejected), and the model the
  stations then serve (the promoted one, or the candidate a researcher activates over REST
  with ``force`` when four tiny routes rejected it) is what the next frames carry.
* **Two stations:** two servers on one database (``HILOBC_STATION`` differs), one trainer. Both
  record; the round's D_EH holds both stations' episodes and their intervention frames; both
  serve the new model.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import websockets.sync.client as ws_client

from tests.conftest import drop_pg_database, pg_database
from tests.e2e.test_serve import free_port, stop, wait_for
from tests.reaper import spawn
from tests.test_deploy import compose_config
from workflow.validation import promotion_decision

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
ROOT = Path(__file__).resolve().parents[2]
TOKEN = "topology-test-token-0123456789"
# Not in docker-compose.yml (compose leaves them at their defaults); the test's own.
EXTRA = {
    "HILOBC_UI": "false",
    "HILOBC_ROUTES": '["tiny-00", "tiny-01"]',
    "HILOBC_EPISODE_FRAMES": "45",
    "HILOBC_AUTO_ROUNDS": "false",
    "HILOBC_ROUND_PREVALIDATE": "false",
    "HILOBC_LEASE_S": "6",
    # Rounds that fit a test: heads only on cached tokens, the steer-only gate.
    "HILOBC_ROUND_FREEZE_TRUNK": "true",
    "HILOBC_ROUND_FUSION": "gate",
    "HILOBC_ROUND_STEER_ONLY": "true",
}


def compose_services(tmp: Path, station: str) -> dict:
    """``docker-compose config`` of the shipped file, with ``.env.example`` as the station's
    ``.env`` (its secrets and round scale set as a lab would)."""
    env = (ROOT / ".env.example").read_text()
    for k, v in {"HILOBC_API_TOKEN": TOKEN, "POSTGRES_PASSWORD": "topology",
                 "HILOBC_STATION": station, "HILOBC_ROUND_SCALE": "ci"}.items():  # fmt: skip
        lines = [ln for ln in env.splitlines() if not ln.startswith(f"{k}=")]
        env = "\n".join([*lines, f"{k}={v}"]) + "\n"
    f = tmp / f"{station}.env"
    f.write_text(env)
    return compose_config(f, tmp)["services"]


class Topology:
    """The compose services of one or more stations, run as processes on one database."""

    def __init__(self, tmp: Path, db_url: str) -> None:
        self.tmp, self.db_url = tmp, db_url
        self.models = tmp / "models"  # the `models` volume, shared by server and trainer
        self.models.mkdir()
        self.procs: list[subprocess.Popen] = []

    def env(self, service: dict, port: int | None = None) -> dict:
        given = dict(service.get("environment") or {})
        assert not set(EXTRA) & set(given), "the test must not override compose's settings"
        assert "@db:5432/" in given["HILOBC_DB_URL"]
        over = {"HILOBC_DB_URL": self.db_url, "HILOBC_MODELS_DIR": str(self.models)}
        if port is not None:
            assert given["HILOBC_HOST"] == "0.0.0.0" and given["HILOBC_PORT"] == "8000"
            over |= {"HILOBC_HOST": "127.0.0.1", "HILOBC_PORT": str(port)}
        outer = {k: v for k, v in os.environ.items() if not k.startswith("HILOBC_")}
        return {**outer, **given, **EXTRA, **over}

    @staticmethod
    def argv(service: dict) -> list[str]:
        cmd = list(service["command"])
        assert cmd[0] == "hilobc"
        return [sys.executable, "-m", "hilobc", *cmd[1:]]

    def run(self, service: dict) -> subprocess.CompletedProcess:
        return subprocess.run(self.argv(service), cwd=ROOT, env=self.env(service),
                              capture_output=True, text=True, timeout=120)  # fmt: skip

    def start(self, name: str, service: dict, port: int | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "a")  # noqa: SIM115
        p = spawn(self.argv(service), cwd=ROOT, env=self.env(service, port), stdout=log,
                  stderr=subprocess.STDOUT, text=True)  # fmt: skip
        self.procs.append(p)
        return p

    def server(self, name: str, service: dict) -> tuple[subprocess.Popen, httpx.Client]:
        p, c = self.start_server(name, service)
        self.wait_up(name, p, c)
        return p, c

    def start_server(self, name: str, service: dict) -> tuple[subprocess.Popen, httpx.Client]:
        port = free_port()
        p = self.start(name, service, port)
        c = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10,
                         headers={"Authorization": f"Bearer {TOKEN}"})  # fmt: skip
        return p, c

    def wait_up(self, name: str, p: subprocess.Popen, c: httpx.Client) -> None:
        def up() -> bool:
            if p.poll() is not None:
                raise AssertionError(f"{name} exited: {(self.tmp / f'{name}.log').read_text()}")
            try:
                return c.get("/api/session").json()["state"] == "running"
            except (httpx.HTTPError, KeyError, ValueError):
                return False

        wait_for(up, 120)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                stop(p, 30)


def supervise(c: httpx.Client, frames: int = 30, limit_s: float = 90.0) -> None:
    """A supervisor's takeover and manual input over the control WebSocket, then release.

    It waits for the station's loop to drive (a station that is still building its world
    would consume the takeover and the release in one tick) and holds manual control for
    ``frames`` frames as the server reports them, not for a wall-clock time: two stations
    and a trainer on two cores tick slower than 15 Hz."""
    url = str(c.base_url).replace("http", "ws", 1) + "/api/control/ws"
    t0, seq, sent = time.monotonic(), 0, 0.0
    with ws_client.connect(url, additional_headers={"Authorization": f"Bearer {TOKEN}"},
                           open_timeout=10) as w:  # fmt: skip

        def state() -> dict | None:
            try:
                m = json.loads(w.recv(timeout=0.05))
            except TimeoutError:
                return None
            return m if m.get("type") == "state" else None

        while (s := state()) is None or s["mode"] not in ("autonomous", "takeover_requested"):
            assert time.monotonic() - t0 < limit_s, "the station never started driving"
        w.send(json.dumps({"type": "takeover"}))
        asked, manual = time.monotonic(), set()
        while len(manual) < frames:
            assert time.monotonic() - t0 < limit_s, f"only {len(manual)} manual frames"
            if time.monotonic() - sent >= 0.05:  # 20 Hz, as a pad sends
                seq, sent = seq + 1, time.monotonic()
                w.send(json.dumps({"type": "input", "steer": 0.0, "throttle": 0.3,
                                   "brake": 0.0, "seq": seq}))  # fmt: skip
            if (s := state()) is not None and s["mode"] == "manual":
                manual.add(s["frame"])
            elif s is not None and s["mode"] == "deadman":
                w.send(json.dumps({"type": "rearm"}))
            elif s is not None and s["mode"] == "autonomous" and time.monotonic() - asked > 2:
                # The episode ended under the supervisor: the next one starts autonomous.
                asked = time.monotonic()
                w.send(json.dumps({"type": "takeover"}))
        w.send(json.dumps({"type": "release"}))


def intervention_frames(c: httpx.Client, station: str | None = None) -> int:
    eps = c.get("/api/episodes", params={"limit": 500}).json()["episodes"]
    return interventions_in(c, {e["id"] for e in eps if station in (None, e["station"])})


def interventions_in(c: httpx.Client, episode_ids: set[int]) -> int:
    """Intervention frames recorded in these episodes."""
    n = 0
    for eid in episode_ids:
        d = c.get(f"/api/episodes/{eid}", params={"limit": 1000}).json()
        n += sum(f["intervention"] not in (None, "none") for f in d["frames"])
    return n


def round_of(c: httpx.Client, rid: int) -> dict:
    return c.get(f"/api/training/rounds/{rid}").json()


def finished_episodes(c: httpx.Client, station: str) -> int:
    eps = c.get("/api/episodes", params={"limit": 500}).json()["episodes"]
    return sum(e["status"] == "finished" and e["station"] == station for e in eps)


def swap_to_candidate(c: httpx.Client, summary: dict) -> int:
    """The version the stations must serve next: the promoted candidate, or (when validation
    rejected it, which the CI scale's four tiny routes may well do) the candidate activated by
    a researcher over REST, which the stations follow the same way). A rejected version needs
    ``force``: without it the registry refuses (409)."""
    cand = summary["candidate"]
    # The trainer validated and decided: its decision is the paired rule (the settings'
    # defaults) applied to the per-route validation figures it recorded, and the registry says so.
    val = {"routes": summary["val_routes"], "is": summary["val_is"]}
    opt = {"routes": summary["val_routes_opt"], "is": summary["val_is_opt"]}
    assert val["routes"] and set(val["routes"]) == set(opt["routes"]), summary
    assert promotion_decision(val, opt)["promoted"] == summary["promoted"], summary
    status = {m["id"]: m["status"] for m in c.get("/api/models").json()["models"]}
    assert status[cand] == ("active" if summary["promoted"] else "rejected"), status
    if not summary["promoted"]:
        assert c.post(f"/api/models/{cand}/activate").status_code == 409
        r = c.post(f"/api/models/{cand}/activate", params={"force": "true"})
        assert r.json() == {"active": cand}
    return cand


def test_compose_topology_round_and_trainer_kill(tmp_path):
    services = compose_services(tmp_path, "station-1")
    db = pg_database()
    topo = Topology(tmp_path, db)
    try:
        # Migrations: exactly once; a second start finds them done.
        first, second = topo.run(services["migrate"]), topo.run(services["migrate"])
        assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
        assert "upgraded from empty; at revision" in first.stdout, first.stdout
        rev = first.stdout.split("at revision ")[1].split()[0]
        assert f"already at revision {rev} (head {rev})" in second.stdout, second.stdout
        trainer = topo.start("trainer", services["trainer"])
        _, c = topo.server("server", services["server"])
        s = c.get("/api/session").json()
        assert s["model_version"] == 1
        # The token guards what moves the car: without it the REST route refuses.
        assert httpx.post(f"{c.base_url}/api/training/rounds").status_code == 401
        supervise(c)
        wait_for(lambda: intervention_frames(c, "station-1") >= 20, 30)
        wait_for(lambda: finished_episodes(c, "station-1") >= 2, 60)
        r = c.post("/api/training/rounds")
        assert r.status_code == 202, r.text
        rid = r.json()["id"]
        wait_for(lambda: round_of(c, rid)["status"] == "running", 120)
        trainer.send_signal(signal.SIGKILL)
        trainer.wait(10)
        wait_for(lambda: round_of(c, rid)["status"] == "failed", 30)
        assert c.get("/api/session").json()["model_version"] == 1  # the served model stays
        # A restarted trainer (compose's `restart: unless-stopped`) runs the next round.
        topo.start("trainer", services["trainer"])
        rid2 = c.post("/api/training/rounds").json()["id"]
        wait_for(lambda: round_of(c, rid2)["status"] in ("finished", "failed"), 480)
        got = round_of(c, rid2)
        assert got["status"] == "finished", got["error"]
        summary = got["summary"]
        assert summary["parent"] == 1 and summary["candidate"] >= 2
        want = swap_to_candidate(c, summary)
        wait_for(lambda: c.get("/api/session").json()["model_version"] == want, 60)

        # ... and the frames recorded from then on carry the new version.
        def carried() -> bool:
            ep = c.get("/api/episodes", params={"limit": 1}).json()["episodes"][0]
            fr = c.get(f"/api/episodes/{ep['id']}", params={"limit": 1000}).json()["frames"]
            return any(f["model_version_id"] == want for f in fr)

        wait_for(carried, 30)
    finally:
        topo.close()
        drop_pg_database(db)


def test_two_stations_share_one_round(tmp_path):
    s1, s2 = compose_services(tmp_path, "bay-1"), compose_services(tmp_path, "bay-2")
    assert s1["server"]["environment"]["HILOBC_STATION"] == "bay-1"
    assert s2["server"]["environment"]["HILOBC_STATION"] == "bay-2"
    db = pg_database()
    topo = Topology(tmp_path, db)
    try:
        assert topo.run(s1["migrate"]).returncode == 0
        topo.start("trainer", s1["trainer"])
        # Both stations start together on the fresh registry: pi_0 is registered once.
        p1, c1 = topo.start_server("server-bay-1", s1["server"])
        p2, c2 = topo.start_server("server-bay-2", s2["server"])
        topo.wait_up("server-bay-1", p1, c1)
        topo.wait_up("server-bay-2", p2, c2)
        assert [m["id"] for m in c1.get("/api/models").json()["models"]] == [1]
        supervise(c1)
        supervise(c2)
        for c, st in ((c1, "bay-1"), (c2, "bay-2")):
            wait_for(lambda c=c, st=st: finished_episodes(c, st) >= 2, 90)
            assert intervention_frames(c, st) >= 20, st
        # One database: each station sees the other's episodes, with their station.
        stations = {e["station"] for e in c1.get("/api/episodes").json()["episodes"]}
        assert stations == {"bay-1", "bay-2"}
        # Either station may request; the second request while one is open is refused.
        rid = c2.post("/api/training/rounds").json()["id"]
        assert c1.post("/api/training/rounds").status_code == 409
        wait_for(lambda: round_of(c1, rid)["status"] in ("finished", "failed"), 480)
        got = round_of(c1, rid)
        assert got["status"] == "finished", got["error"]
        # D_EH was built from both stations' episodes.
        eps = set(got["dataset"]["episodes"])
        by_station: dict[str, set] = {}
        for e in c1.get("/api/episodes", params={"limit": 500}).json()["episodes"]:
            by_station.setdefault(e["station"], set()).add(e["id"])
        assert eps & by_station["bay-1"] and eps & by_station["bay-2"], (eps, by_station)
        # ... and its intervention frames come from both stations' supervisors.
        for st in ("bay-1", "bay-2"):
            assert interventions_in(c1, eps & by_station[st]) > 0, st
        want = swap_to_candidate(c1, got["summary"])
        for c in (c1, c2):  # every station follows the registry and swaps
            wait_for(lambda c=c: c.get("/api/session").json()["model_version"] == want, 60)
    finally:
        topo.close()
        drop_pg_database(db)
