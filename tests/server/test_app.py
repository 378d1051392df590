"""The live server's REST API and control WebSocket, on the real app (lifespan, loop thread,
recorder, registry; the trainer and the dashboard are off here: tests/e2e runs them)."""

import io
import json
import time

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.settings import Settings
from workflow.control import UNDERSTOOD

pytestmark = pytest.mark.server

SESSION_FIELDS = ("frame", "route", "agent", "mode", "speed", "heading", "x", "y", "ds", "rc",
                  "is", "t", "p_to", "model_version")  # fmt: skip


def wait_for(cond, timeout: float = 20.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.03)


def settings(tmp, **kw) -> Settings:
    base = dict(db_url=f"sqlite:///{tmp}/live.db", ui=False, trainer_mode="off",
                routes=["tiny-00", "tiny-01"], models_dir=str(tmp / "models"), auto_rounds=False,
                allowed_hosts=["testserver"])  # fmt: skip
    return Settings(**{**base, **kw})


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    with TestClient(create_app(settings(tmp, station="bay-2"))) as c:
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        yield c


@pytest.mark.parametrize("bad", ["", "a b", "x" * 65, "<b>", "-lead"])
def test_a_station_name_is_checked(tmp_path, bad):
    with pytest.raises(ValueError, match="station"):
        settings(tmp_path, station=bad)


def test_session_reports_the_frame(client):
    s = client.get("/api/session").json()
    for k in SESSION_FIELDS:
        assert k in s, k
    assert s["agent"] == "weak" and s["route"] == "tiny-00" and s["mode"] == "autonomous"
    assert s["model_version"] == 1 and s["model"] == "v1"  # the shipped pi_0, registered
    f0 = s["frame"]
    wait_for(lambda: client.get("/api/session").json()["frame"] >= f0 + 5)
    s = client.get("/api/session").json()
    # The shipped pi_0 beside the weak agent, a few frames into tiny-00: moving, P_to a real
    # probability (not saturated), the running DS the route completion times the penalty.
    assert s["speed"] > 0 and 0 < s["p_to"] < 1 and 0 < s["rc"] < 100
    assert s["ds"] == pytest.approx(s["rc"] * s["is"], abs=0.01), s
    assert client.get("/health").json()["status"] == "ok"


def test_control_over_rest(client):
    r = client.post("/api/control/release")
    # The 409 names the supervisor's moves only (the loop's own alert / clear are not sendable).
    assert r.status_code == 409 and r.json()["detail"].endswith("allowed now: prompt, takeover")
    assert client.post("/api/control/takeover").status_code == 200
    wait_for(lambda: client.get("/api/session").json()["mode"] == "manual")
    r = client.post("/api/control/action", json={"steer": -0.2, "throttle": 0, "brake": 0.5,
                                                 "seq": 77})  # fmt: skip
    assert r.status_code == 200
    wait_for(lambda: client.get("/api/session").json()["input_seq"] == 77)
    s = client.get("/api/session").json()
    assert s["a_human"] == [-0.2, 0.0, 0.5] and s["a_exec"] == [-0.2, 0.0, 0.5]
    for bad in ({"steer": 2}, {"brake": -1}, {"steer": "left"}, {"gas": 1}):
        assert client.post("/api/control/action", json=bad).status_code == 422
    assert client.post("/api/control/release").status_code == 200
    wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")
    r = client.post("/api/control/prompt", json={"text": "do a barrel roll"})
    assert r.status_code == 422
    assert "take the exit" in r.json()["detail"][0]["understood"]
    r = client.post("/api/control/prompt", json={"text": "slow down please"})
    assert r.status_code == 200 and r.json()["command"] == "slow_down"
    wait_for(lambda: client.get("/api/session").json()["mode"] == "prompt")
    assert client.post("/api/control/release").status_code == 200
    wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")


def test_websocket_drives_and_the_deadman_stops_a_quiet_client(client):
    with client.websocket_connect("/api/control/ws") as ws:
        ws.send_json({"type": "takeover"})
        for i in range(30):  # 50 Hz input for 0.6 s
            ws.send_json({"type": "input", "steer": 0.1, "throttle": 0.3, "brake": 0.0,
                          "seq": 1000 + i})  # fmt: skip
            time.sleep(0.02)
        while (st := ws.receive_json())["type"] == "ping":
            pass
        assert st["type"] == "state"
        wait_for(lambda: client.get("/api/session").json()["input_seq"] == 1029)
        assert client.get("/api/session").json()["mode"] == "manual"
        ws.send_json({"type": "bogus"})
        while (m := ws.receive_json())["type"] != "error":
            pass
        assert "unknown message type" in m["detail"]
        # The client goes quiet: the car brakes and stays stopped.
        t0 = time.monotonic()
        wait_for(lambda: client.get("/api/session").json()["mode"] == "deadman", 3.0)
        assert time.monotonic() - t0 < 1.0
        ws.send_json({"type": "input", "steer": 0, "throttle": 1.0, "brake": 0, "seq": 5000})
        time.sleep(0.3)
        s = client.get("/api/session").json()
        assert s["mode"] == "deadman" and s["a_exec"] == [0.0, 0.0, 1.0]
        ws.send_json({"type": "release"})  # refused: re-arm first
        while (m := ws.receive_json())["type"] != "error":
            pass
        assert "rearm" in m["detail"]
        ws.send_json({"type": "rearm"})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "manual")
        ws.send_json({"type": "release"})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")


def test_the_holder_closing_its_connection_brakes_at_once(client):
    with client.websocket_connect("/api/control/ws") as ws:
        ws.send_json({"type": "takeover"})
        ws.send_json({"type": "input", "steer": 0, "throttle": 0.5, "brake": 0, "seq": 1})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "manual")
        ws.send_json({"type": "heartbeat"})
        f_open = client.get("/api/session").json()["frame"]  # the last frame seen before closing
    wait_for(lambda: client.get("/api/session").json()["mode"] == "deadman", 2.0)
    ev = client.get(f"/api/episodes/{client.get('/api/session').json()['episode_id']}").json()
    dm = ev["events"][-1]
    assert dm["event"] == "deadman" and dm["detail"] == "the supervisor's connection closed"
    # Counted in the server's frames (15 Hz), not in this client's polling: the stop came with
    # the close, within 4 frames (0.27 s), not after the deadman's 0.5 s (8 frames) of silence.
    assert 0 <= dm["frame"] - f_open <= 4, (f_open, dm)
    client.post("/api/control/rearm")
    wait_for(lambda: client.get("/api/session").json()["mode"] == "manual")
    client.post("/api/control/release")
    wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")


def test_injected_link_delay_caps_manual_speed(client):
    """A client that answers the server's pings 700 ms late (a slow link: the estimate is half
    the round trip plus half a tick) while its input keeps flowing: the latency estimate passes
    300 ms, and full throttle in manual mode no longer accelerates past the cap."""
    from workflow.control import LATENCY_SPEED_CAP

    with client.websocket_connect("/api/control/ws") as ws:
        ws.send_json({"type": "takeover"})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "manual")
        t0, seq, capped, due = time.monotonic(), 0, [], []
        while time.monotonic() - t0 < 6.0:
            m = ws.receive_json()
            if m["type"] == "ping":
                due.append((time.monotonic() + 0.7, m["ts"]))  # the injected delay
            while due and due[0][0] <= time.monotonic():
                ws.send_json({"type": "pong", "ts": due.pop(0)[1]})
            seq += 1
            ws.send_json({"type": "input", "steer": 0, "throttle": 1.0, "brake": 0, "seq": seq})
            if m["type"] == "state" and m["latency_ms"] is not None:
                capped.append((m["latency_ms"], m["speed"], m["speed_capped"]))
        s = client.get("/api/session").json()
        assert s["latency_ms"] > 300 and s["mode"] == "manual"
        assert any(c for _, _, c in capped)
        assert max(v for _, v, _ in capped[len(capped) // 2 :]) < LATENCY_SPEED_CAP + 1.5
        ws.send_json({"type": "release"})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")


def test_episodes_frames_views_and_events(client):
    eps = client.get("/api/episodes").json()
    assert eps["total"] >= 1
    ep = eps["episodes"][-1]  # the first live episode
    assert ep["mode"] == "live" and ep["supervisor"] == "human:supervisor"
    assert ep["station"] == "bay-2"  # HILOBC_STATION, on every episode the server records
    wait_for(lambda: client.get(f"/api/episodes/{ep['id']}").json()["frames_total"] > 20)
    d = client.get(f"/api/episodes/{ep['id']}", params={"limit": 5, "offset": 2}).json()
    assert [f["index"] for f in d["frames"]] == [2, 3, 4, 5, 6] and d["station"] == "bay-2"
    assert all(f["model_version_id"] == 1 for f in d["frames"])
    assert any(e["event"] == "takeover" for e in d["events"])
    img = client.get(f"/api/episodes/{ep['id']}/frames/3/views/middle.jpg")
    assert img.status_code == 200 and img.headers["content-type"] == "image/jpeg"
    arr = cv2.imdecode(np.frombuffer(img.content, np.uint8), cv2.IMREAD_COLOR)
    assert arr.shape == (144, 256, 3)
    assert client.get(f"/api/episodes/{ep['id']}/frames/999999/views/left.jpg").status_code == 404
    assert client.get(f"/api/episodes/{ep['id']}/frames/3/views/rear.jpg").status_code == 422
    assert client.get("/api/episodes/987654").status_code == 404
    assert client.get("/api/episodes", params={"limit": 0}).status_code == 422


def test_relabel_a_recorded_span(client):
    ep = client.get("/api/episodes").json()["episodes"][-1]["id"]
    wait_for(lambda: client.get(f"/api/episodes/{ep}").json()["frames_total"] > 12)
    r = client.post(f"/api/episodes/{ep}/relabels",
                    json={"start": 3, "end": 9, "reviewer": "ana", "action": [0.2, 0.0, 0.5]})  # fmt: skip
    assert r.status_code == 201, r.text
    # Frames of the span nobody corrected live enter D_IA: exactly those, and there are some.
    fr = client.get(f"/api/episodes/{ep}", params={"limit": 20}).json()["frames"]
    uncorrected = sum(1 for f in fr if 3 <= f["index"] < 9 and f["intervention"] == "none")
    assert uncorrected > 0
    assert r.json()["reviewer"] == "ana" and r.json()["frames"] == uncorrected
    got = client.get(f"/api/episodes/{ep}/relabels").json()["relabels"]
    assert [(x["start"], x["end"], x["action"]) for x in got] == [(3, 9, [0.2, 0.0, 0.5])]
    for body, code, why in (
        ({"start": 3, "end": 9, "reviewer": "ana"}, 422, "action"),
        ({"start": 3, "end": 9, "reviewer": "ana", "command": "fly away"}, 422, "understand"),
        ({"start": 3, "end": 10**7, "reviewer": "ana", "command": "stop"}, 422, "at most"),
        ({"start": 3, "end": 9, "reviewer": "ana", "action": [3, 0, 0]}, 422, "steer"),
    ):
        r = client.post(f"/api/episodes/{ep}/relabels", json=body)
        assert r.status_code == code and why in r.text, r.text
    r = client.post("/api/episodes/987654/relabels",
                    json={"start": 0, "end": 2, "reviewer": "a", "command": "stop"})  # fmt: skip
    assert r.status_code == 404


def test_every_422_reads_one_way(client):
    """A value the schema accepts and a service refuses (an unknown route, agent, model,
    command; a bad span or channel) is a 422 in FastAPI's own shape: ``detail`` a list of where
    (``loc``, naming the field) and why (``msg``), so a client reads every 422 alike."""
    ep = client.get("/api/episodes").json()["episodes"][-1]["id"]
    cases = (
        ("put", "/api/session", {"route": "nope-99"}, ["body", "route"], "unknown route"),
        ("put", "/api/session", {"playlist": ["tiny-00", "nope-98"]}, ["body", "playlist"],
         "nope-98"),
        ("put", "/api/session", {"agent": "expert"}, ["body", "agent"], "expert is the supervisor"),
        ("put", "/api/session", {"model": "/no/such/model"}, ["body", "model"], "no such"),
        ("post", "/api/control/prompt", {"text": "do a barrel roll"}, ["body", "text"],
         "understood"),
        ("post", "/api/evaluations", {"suite": "nowhere"}, ["body", "suite"], "unknown suite"),
        ("post", "/api/evaluations", {"suite": "tiny-00", "agent": "pilot"}, ["body", "agent"],
         "unknown agent"),
        ("post", "/api/evaluations", {"suite": "tiny-00", "model": "999"}, ["body", "model"],
         "no model version 999"),
        ("post", f"/api/episodes/{ep}/relabels", {"start": 3, "end": 9, "reviewer": "ana"},
         ["body"], "action"),
        ("post", f"/api/episodes/{ep}/relabels",
         {"start": 3, "end": 9, "reviewer": "ana", "command": "fly away"}, ["body", "command"],
         "understood"),
        ("post", f"/api/episodes/{ep}/relabels",
         {"start": 3, "end": 9, "reviewer": "ana", "action": [3, 0, 0]}, ["body", "action"],
         "steer"),
        ("post", "/api/control/action", {"steer": 2}, ["body", "steer"], "less than"),
        # A person's text is one printable line, refused in words (not as a regular expression).
        ("post", "/api/training/rounds", {"note": "bad\nnote"}, ["body", "note"], "U+000A"),
        ("post", f"/api/episodes/{ep}/relabels",
         {"start": 3, "end": 9, "reviewer": "me\u0007x", "command": "stop"},
         ["body", "reviewer"], "one line of printable text"),
        ("post", "/api/control/prompt", {"text": "stop\u202e"}, ["body", "text"], "U+202E"),
    )  # fmt: skip
    for method, path, body, loc, why in cases:
        r = getattr(client, method)(path, json=body)
        assert r.status_code == 422, (path, body, r.status_code, r.text)
        detail = r.json()["detail"]
        assert isinstance(detail, list) and detail, (path, body, r.text)
        assert all({"loc", "msg", "type"} <= set(d) for d in detail), (path, body, detail)
        assert detail[0]["loc"] == loc and why in r.text, (path, body, detail)
    r = client.post("/api/control/prompt", json={"text": "do a barrel roll"})
    assert "take the exit" in r.json()["detail"][0]["understood"]
    assert r.json()["detail"][0]["msg"].endswith(UNDERSTOOD[-1]), r.text  # whole, not cut off


def test_training_rounds_queue_and_cancel(client):
    bad = client.post("/api/training/rounds", json={"note": "a\u0000b"})
    assert bad.status_code == 422 and "note" in bad.text  # one line of printable text
    r = client.post("/api/training/rounds", json={"note": "after the night drives"})
    assert r.status_code == 202
    rid = r.json()["id"]
    got = client.get(f"/api/training/rounds/{rid}").json()
    assert got["status"] == "queued" and got["trigger"] == "request"
    assert got["note"] == "after the night drives"  # kept, not only validated
    assert client.get("/api/training/rounds").json()["rounds"][0]["id"] == rid
    # One round at a time (issue "guard" 10; the dashboard already refused a second one).
    again = client.post("/api/training/rounds")
    assert again.status_code == 409 and f"round {rid} is already queued" in again.text
    assert client.post(f"/api/training/rounds/{rid}/cancel").json()["status"] == "cancelled"
    assert client.get(f"/api/training/rounds/{rid}").json()["finished_at"]  # when it ended
    assert client.post(f"/api/training/rounds/{rid}/cancel").status_code == 409
    assert client.get("/api/training/rounds/424242").status_code == 404


def test_evaluations_queue_and_run_in_the_worker(client):
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    for bad in ({"suite": "nowhere"}, {"suite": "tiny-00", "agent": "pilot"},
                {"suite": "tiny-00", "model": "/no/model"},
                {"suite": "tiny-00", "model": "\u00b2"},  # a digit, not a version id
                {"suite": "tiny-00", "model": "1" * 30}):  # past a 64-bit id  # fmt: skip
        r = client.post("/api/evaluations", json=bad)
        assert r.status_code == 422, bad
    # An unknown version is named in the API's words, never with the server's database URL.
    r = client.post("/api/evaluations", json={"suite": "tiny-00", "model": "999"})
    assert r.status_code == 422 and r.json()["detail"][0]["msg"] == (
        "no model version 999 (GET /api/models lists them)")  # fmt: skip
    r = client.post("/api/evaluations", json={"suite": "tiny-00,tiny-01", "agent": "weak"})
    assert r.status_code == 202
    eid = r.json()["id"]
    got = client.get(f"/api/evaluations/{eid}").json()
    assert got["status"] == "queued" and got["queue_position"] == 1, got
    # The trainer worker's loop, once, in this process (the app here has trainer=off).
    import torch

    worker_main(client.app.state.settings.db_url, JOBS, once=True, threads=torch.get_num_threads())
    ev = client.get(f"/api/evaluations/{eid}").json()
    assert ev["status"] == "finished", ev["error"]
    assert ev["model_version"] == 1 and [r["route"] for r in ev["routes"]] == ["tiny-00", "tiny-01"]
    assert ev["routes_done"] == ev["routes_total"] == 2
    # The worker's figures are the evaluation's: the same routes, agent, model and seed run here
    from sim.hil.evaluate import evaluate
    from storage import registry

    v1 = registry.get(client.app.state.live.engine, 1)
    want = evaluate(["tiny-00", "tiny-01"], "weak", seed=0, workers=1, policy=(
        "mobc", {"path": v1.checkpoint_path, "sha256": v1.sha256, "version": 1}))  # fmt: skip
    assert ev["groups"]["tiny"]["ds"] == pytest.approx(want["groups"]["tiny"]["ds"], abs=1e-6)
    assert ev["groups"]["tiny"]["p_to_mean"] is not None
    assert client.get("/api/evaluations").json()["evaluations"][0]["id"] == eid
    assert client.get("/api/evaluations/99999").status_code == 404
    r = client.post("/api/evaluations/99999/cancel")
    assert r.status_code == 404 and r.json()["detail"] == "no evaluation 99999"
    r = client.post(f"/api/evaluations/{eid}/cancel")  # it has finished
    assert r.status_code == 409 and r.json()["detail"]


def test_models_activate_and_rollback(client):
    m = client.get("/api/models").json()
    assert m["active"] == 1 and m["serving"] == 1 and m["models"][0]["role"] == "pi0"
    assert client.post("/api/models/999/activate").status_code == 404
    r = client.post("/api/models/rollback")
    assert r.status_code == 409  # nothing to roll back to


def test_activate_swaps_in_and_rollback_restores_from_memory(client):
    from storage import registry
    from storage.engine import write_transaction
    from trainer.agent import resolve_model

    lv = client.app.state.live
    ref = resolve_model("pi0")
    rec1 = registry.get(lv.engine, 1)
    v2 = write_transaction(lv.engine, lambda s: registry.register_in(
        s, ref.path, rec1.sha256, rec1.config, role="candidate", parent_id=1))  # fmt: skip
    assert client.post(f"/api/models/{v2}/activate").json() == {"active": v2}
    wait_for(lambda: client.get("/api/session").json()["model_version"] == v2)
    eps = client.get("/api/episodes").json()["episodes"]
    f = client.get(f"/api/episodes/{eps[0]['id']}", params={"limit": 1000}).json()["frames"]
    assert {x["model_version_id"] for x in f} <= {1, v2}
    # Roll back: v1 is still loaded, so it serves again on the next tick after the watcher looks.
    tick0 = client.get("/api/session").json()["tick"]
    assert client.post("/api/models/rollback").json() == {"active": 1}
    wait_for(lambda: client.get("/api/session").json()["model_version"] == 1, 5.0)
    assert client.get("/api/session").json()["tick"] - tick0 <= 15  # within a second
    assert client.get("/api/models").json()["active"] == 1


def test_a_rejected_model_needs_force(client):
    from storage import registry
    from storage.engine import write_transaction

    lv = client.app.state.live
    rec1 = registry.get(lv.engine, 1)
    v2 = write_transaction(lv.engine, lambda s: registry.register_in(
        s, rec1.checkpoint_path, rec1.sha256, rec1.config, role="candidate", parent_id=1))  # fmt: skip
    registry.set_status(lv.engine, v2, "rejected")
    r = client.post(f"/api/models/{v2}/activate")
    assert r.status_code == 409 and "rejected" in r.json()["detail"] and "force" in r.text
    assert client.get("/api/models").json()["active"] == 1
    assert client.post(f"/api/models/{v2}/activate", params={"force": "maybe"}).status_code == 422
    assert client.post(f"/api/models/{v2}/activate", params={"force": "true"}).json() == {
        "active": v2}  # fmt: skip
    # The module's server serves pi_0 again for the tests after this one.
    assert client.post("/api/models/1/activate").json() == {"active": 1}
    wait_for(lambda: client.get("/api/session").json()["model_version"] == 1)


def test_capacity_trigger_queues_a_round(tmp_path):
    with TestClient(create_app(settings(tmp_path, capacity=10, auto_rounds=True,
                                        model=None))) as c:  # fmt: skip
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        with c.websocket_connect("/api/control/ws") as ws:
            ws.send_json({"type": "takeover"})
            for i in range(30):  # 1.5 s of manual driving: > 10 intervention frames
                ws.send_json({"type": "input", "throttle": 0.2, "seq": i})
                time.sleep(0.05)
            ws.send_json({"type": "release"})
        wait_for(lambda: c.get("/api/training/rounds").json()["rounds"], 15.0)
        r = c.get("/api/training/rounds").json()["rounds"][0]
        assert r["trigger"] == "capacity" and r["status"] == "queued"
        time.sleep(4.5)  # one open round at a time: no second one while it waits
        assert len(c.get("/api/training/rounds").json()["rounds"]) == 1


def test_deadman_frames_and_a_cancel_do_not_fire_the_capacity_trigger(tmp_path):
    """Issue "cockpit" 7: a deadman stop is no correction (it filled the buffer and started a
    round nobody asked for), and a cancelled round is not followed by another on its frames."""
    with TestClient(create_app(settings(tmp_path, capacity=10, auto_rounds=True, model=None,
                                        deadman_s=0.2))) as c:  # fmt: skip
        wait_for(lambda: c.get("/api/session").json()["state"] == "running")
        with c.websocket_connect("/api/control/ws") as ws:
            ws.send_json({"type": "takeover"})
            wait_for(lambda: c.get("/api/session").json()["mode"] == "deadman", 5.0)
            time.sleep(3.0)  # 45 deadman-braked frames, recorded as the supervisor's
        frames = c.get("/api/session/stats").json()["intervention_frames"]
        assert frames >= 20, frames
        time.sleep(4.5)  # two looks of the trigger
        assert c.get("/api/training/rounds").json()["rounds"] == []
        c.post("/api/control/rearm")
        with c.websocket_connect("/api/control/ws") as ws:
            ws.send_json({"type": "takeover"})
            for i in range(30):  # real corrections: the trigger fires
                ws.send_json({"type": "input", "throttle": 0.2, "seq": i})
                time.sleep(0.05)
            ws.send_json({"type": "release"})
        wait_for(lambda: c.get("/api/training/rounds").json()["rounds"], 15.0)
        rid = c.get("/api/training/rounds").json()["rounds"][0]["id"]
        assert c.post(f"/api/training/rounds/{rid}/cancel").json()["status"] == "cancelled"
        time.sleep(5.0)
        assert [r["id"] for r in c.get("/api/training/rounds").json()["rounds"]] == [rid]


def test_health_warns_when_the_loop_is_overloaded(client):
    st = client.app.state.live.loop.stats
    st.recent.clear()
    now = time.monotonic()
    st.recent.extend((now + i * 1e-4, False) for i in range(900))
    assert not any("overloaded" in w for w in client.get("/health").json()["warnings"])
    for i in range(300):  # 20 s of late ticks, as a busy machine gives
        st.recent.append((now + i * 1e-4, True))
    warns = client.get("/health").json()["warnings"]
    assert any(w.startswith("overloaded: ") and "% of the last minute's ticks" in w
               for w in warns), warns  # fmt: skip
    st.recent.clear()


def test_put_session_checks_and_switches(client):
    assert client.put("/api/session", json={"route": "nope-99"}).status_code == 422
    assert client.put("/api/session", json={"agent": "expert"}).status_code == 422
    r = client.put("/api/session", json={"model": "/no/such/model"})
    assert r.status_code == 422 and "no such checkpoint" in r.json()["detail"][0]["msg"]
    # A version named by id is labelled as the active one is ("1" read "1", "active" "v1").
    assert client.put("/api/session", json={"model": "1"}).status_code == 200
    wait_for(lambda: client.get("/api/session").json()["model"] == "v1")
    assert client.put("/api/session", json={"model": "none"}).status_code == 200
    wait_for(lambda: client.get("/api/session").json()["model_version"] is None)
    assert client.get("/api/session").json()["p_to"] is None
    assert (
        client.put("/api/session", json={"route": "tiny-01", "agent": "medium"}).status_code == 200
    )
    wait_for(lambda: (s := client.get("/api/session").json())["route"] == "tiny-01"
             and s["agent"] == "medium" and s["state"] == "running")  # fmt: skip
    assert client.put("/api/session", json={"model": "active"}).status_code == 200
    wait_for(lambda: client.get("/api/session").json()["model_version"] == 1)
    assert client.post("/api/session/pause").status_code == 200
    wait_for(lambda: client.get("/api/session").json()["state"] == "paused")
    assert client.post("/api/session/resume").status_code == 200
    assert client.post("/api/session/fly").status_code == 422


def test_metrics_and_export(client):
    text = client.get("/metrics").text
    for name in ("hilobc_tick_seconds_bucket", "hilobc_tick_rate_hz", "hilobc_tick_overruns",
                 "hilobc_recorder_queue_depth", "hilobc_intervention_frames",
                 "hilobc_active_model_version"):  # fmt: skip
        assert name in text, name
    r = client.get("/api/dataset/export")
    assert r.status_code == 200
    t = pq.read_table(io.BytesIO(r.content))
    assert t.num_rows > 0 and "a_exec" in t.column_names
    e = pq.read_table(io.BytesIO(client.get("/api/dataset/export?table=episodes").content))
    assert "live" in e.column("mode").to_pylist()


def test_body_limit(client):
    big = {"text": "x" * 100_000}
    assert client.post("/api/control/prompt", json=big).status_code == 413

    def chunks():  # no Content-Length: the limit holds for a streamed body too
        for _ in range(100):
            yield b"x" * 1000

    r = client.post("/api/control/prompt", content=chunks(),
                    headers={"content-type": "application/json"})  # fmt: skip
    assert r.status_code == 413


def test_other_origins_cannot_control(client):
    evil = {"Origin": "http://evil.example"}
    assert client.post("/api/session/pause", headers=evil).status_code == 403
    with (
        pytest.raises(WebSocketDisconnect) as e,
        client.websocket_connect("/api/control/ws", headers=evil) as ws,
    ):
        ws.receive_json()
    assert e.value.code == 4403
    own = {"Origin": "http://127.0.0.1:8000"}
    assert client.post("/api/session/resume", headers=own).status_code == 200


def test_dns_rebinding_is_refused(client):
    """Issue "guard" 3: a foreign name that resolves to 127.0.0.1 sent matching Origin and Host
    and passed the origin check. Only loopback, the bound host and configured names answer."""
    rebound = {"Origin": "http://x.example:8000", "Host": "x.example:8000"}
    r = client.post("/api/control/takeover", headers=rebound)
    assert r.status_code == 400 and "Invalid host header" in r.text, r.text
    assert client.get("/api/session", headers={"Host": "x.example"}).status_code == 400
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect("/api/control/ws", headers=rebound) as ws,
    ):
        ws.receive_json()
    assert client.get("/api/session", headers={"Host": "127.0.0.1:8000"}).status_code == 200
    assert client.get("/api/session", headers={"Host": "localhost:8000"}).status_code == 200
    assert client.get("/api/session").json()["mode"] != "manual"  # the takeover never landed


def test_token_guards_every_mutating_route(tmp_path):
    app = create_app(settings(tmp_path, api_token="s3cret", model=None))
    mutating = [(m.upper(), path) for path, ops in app.openapi()["paths"].items()
                for m in ops if m in ("post", "put", "patch", "delete")]  # fmt: skip
    assert len(mutating) >= 12
    with TestClient(app) as c:
        for method, path in mutating:
            url = (path.replace("{action}", "pause").replace("{round_id}", "1")
                   .replace("{version_id}", "1").replace("{eval_id}", "1"))  # fmt: skip
            r = c.request(method, url, json={})
            assert r.status_code == 401, (method, path, r.status_code)
            assert r.json()["detail"] == "a bearer token is required"
            r = c.request(method, url, json={}, headers={"Authorization": "Bearer wrong"})
            assert r.status_code == 401
            # A typo is told apart from a missing header (never which token is right).
            assert r.json()["detail"] == "the bearer token is not this server's", r.text
        ok = c.post("/api/session/pause", headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200
        assert c.get("/api/session").status_code == 200  # reads stay open
        with pytest.raises(WebSocketDisconnect) as e, c.websocket_connect("/api/control/ws") as ws:
            ws.receive_json()
        assert e.value.code == 4401 and "log in" in e.value.reason
        with (
            pytest.raises(WebSocketDisconnect) as e,
            c.websocket_connect("/api/control/ws", headers={"Authorization": "Bearer typo"}) as ws,
        ):
            ws.receive_json()
        assert (e.value.code, e.value.reason) == (4401, "the bearer token is not this server's")
        # A token in the URL is not a credential (it would land in logs and history).
        with (
            pytest.raises(WebSocketDisconnect) as e,
            c.websocket_connect("/api/control/ws?token=s3cret") as ws,
        ):
            ws.receive_json()
        assert e.value.code == 4401
        bearer = {"Authorization": "Bearer s3cret"}
        with c.websocket_connect("/api/control/ws", headers=bearer) as ws:
            ws.send_json({"type": "heartbeat"})
            assert ws.receive_json()["type"] in ("ping", "state")


def test_settings_refusals(tmp_path):
    from pydantic import ValidationError

    for kw in ({"port": 8080, "viser_port": 8080}, {"routes": []}, {"rate_hz": 0},
               {"trainer_mode": "cloud"}, {"nonsense": 1}):  # fmt: skip
        with pytest.raises(ValidationError):
            settings(tmp_path, **kw)
    assert settings(tmp_path, model="none").model is None
    # The rounds' fusion: checked at start, and what a queued round trains with.
    for kw in ({"round_fusion": "gate", "round_tau_on": 0.3, "round_tau_off": 0.5},
               {"round_steer_only": True}, {"round_lr": 0.0}, {"round_fusion": "fuse"},
               {"round_tau_share": 0.05}, {"round_fusion": "blend", "round_tau_share": 0.05},
               {"round_fusion": "gate", "round_tau_share": 1.5}, {"round_agree_steer": 0.25},
               {"round_fusion": "blend", "round_agree_steer": 0.25},
               {"round_fusion": "gate", "round_agree_steer": 0.25, "round_max_hold_s": -1},
               {"round_side_yield": 0.1}, {"round_fusion": "gate", "round_side_yield": 3.0},
               {"round_calibration_folds": 4}, {"round_calibration_folds": 1,
                                                "round_freeze_trunk": True}):  # fmt: skip
        with pytest.raises(ValidationError):
            settings(tmp_path, **kw)
    st = settings(tmp_path, round_fusion="gate", round_steer_only=True, round_freeze_trunk=True,
                  round_lr=1e-4)  # fmt: skip
    fj = st.round_fusion_json()
    assert fj["mode"] == "gate" and fj["steer_only"] and fj["tau_on"] == 0.5
    assert fj["tau_share"] is None
    fj = settings(tmp_path, round_fusion="gate", round_tau_share=0.05).round_fusion_json()
    assert fj["tau_share"] == 0.05
    fj = settings(tmp_path, round_fusion="gate", round_agree_steer=0.25).round_fusion_json()
    assert fj["agree_steer"] == 0.25 and fj["max_hold_s"] == 5.0
    assert st.round_fusion_json()["agree_steer"] is None
    fj = settings(tmp_path, round_fusion="blend", round_side_yield=0.1).round_fusion_json()
    assert fj["side_yield"] == 0.1 and st.round_fusion_json()["side_yield"] is None
    assert st.round_train_options() == {"freeze_trunk": True, "lr": 1e-4}
    assert settings(tmp_path, round_freeze_trunk=True, round_calibration_folds=4
                    ).round_train_options() == {"freeze_trunk": True, "calibration_folds": 4}  # fmt: skip
    assert settings(tmp_path).round_fusion_json() is None
    with pytest.raises(ValidationError):
        settings(tmp_path, round_validation_workers=0)


def test_a_queued_round_carries_the_validation_workers(client):
    spec = client.app.state.live.live_spec()
    assert "validation_workers" in spec and spec["validation_workers"] is None  # the default


def test_teleop_page_is_served(client):
    r = client.get("/teleop")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    for needle in ("keydown", "keyup", "/api/control/ws", "heartbeat", "visibilitychange"):
        assert needle in r.text


def test_one_wheel_between_websocket_clients(client):
    def until(ws, pred):
        while not pred(m := ws.receive_json()):
            pass
        return m

    wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")
    with client.websocket_connect("/api/control/ws") as a, \
            client.websocket_connect("/api/control/ws") as b:  # fmt: skip
        a.send_json({"type": "takeover"})
        until(a, lambda m: m["type"] == "state" and m["mode"] == "manual" and m["wheel"] == "you")
        b.send_json({"type": "takeover"})
        m = until(b, lambda m: m["type"] == "error")
        assert "another supervisor holds control" in m["detail"]
        b.send_json({"type": "input", "throttle": 1.0, "seq": 9})
        assert "observe" in until(b, lambda m: m["type"] == "error")["detail"]
        assert until(b, lambda m: m["type"] == "state")["wheel"] == "other"
        b.send_json({"type": "request_control"})
        until(a, lambda m: m["type"] == "state" and m["control_requested"])
        # B's heartbeats do not count for A: A goes quiet, the deadman stops the car.
        for _ in range(15):
            b.send_json({"type": "heartbeat"})
            time.sleep(0.05)
        wait_for(lambda: client.get("/api/session").json()["mode"] == "deadman", 3)
        a.close()  # the holder leaves: the wheel is free
        time.sleep(0.2)
        b.send_json({"type": "rearm"})
        until(b, lambda m: m["type"] == "state" and m["mode"] == "manual" and m["wheel"] == "you")
        b.send_json({"type": "release"})
        wait_for(lambda: client.get("/api/session").json()["mode"] == "autonomous")


def test_bad_numbers_and_text_are_a_422_never_a_500(client):
    """Issue "guard" 6: a non-finite number or a lone surrogate was a 500 (the 422 echoed the
    input and could not serialise it); a bool or a numeric string was coerced into a number."""
    js = {"content-type": "application/json"}
    for body, field in (('{"steer": NaN}', "steer"), ('{"steer": Infinity}', "steer"),
                        ('{"throttle": 1e400}', "throttle"), ('{"steer": true}', "steer"),
                        ('{"brake": "0.5"}', "brake"), ('{"seq": 1.5}', "seq")):  # fmt: skip
        r = client.post("/api/control/action", content=body, headers=js)
        assert r.status_code == 422, (body, r.status_code, r.text)
        assert r.json()["detail"][0]["loc"][-1] == field, r.text
    r = client.post("/api/control/prompt", content='{"text": "\\ud800 stop"}', headers=js)
    assert r.status_code == 422 and "unicode" in r.text, r.text
    r = client.post("/api/episodes/1/relabels", headers=js,
                    content='{"start": 0, "end": 2, "reviewer": "a", "action": [0, NaN, 1]}')  # fmt: skip
    assert r.status_code == 422, r.text
    # An integer is a number: still accepted where a float is asked for.
    ok = client.post("/api/control/action", json={"steer": 0, "throttle": 1, "brake": 0})
    assert ok.status_code != 422, ok.text


def test_the_control_socket_answers_binary_and_deep_frames(client):
    """Issue "guard" 7: a binary frame (KeyError 'text') and deeply nested JSON (RecursionError)
    dropped the driver's connection with a traceback; both get an error and the socket lives."""
    with client.websocket_connect("/api/control/ws") as ws:

        def error() -> str:
            while (m := ws.receive_json())["type"] != "error":
                pass
            return m["detail"]

        ws.send_bytes(b"\x00\x01")
        assert "binary frames are not accepted" in error()
        ws.send_text("[" * 2000 + "]" * 2000)
        assert "nested too deeply" in error()
        ws.send_text('{"type": "input", "steer": NaN}')
        # Where and why, as REST's 422, and never the input echoed back.
        detail = error()
        assert any("finite" in d["msg"] and d["loc"][-1] == "steer" for d in detail), detail
        assert all(set(d) == {"loc", "msg", "type"} for d in detail)
        assert "nan" not in json.dumps(detail).lower().replace("finite", ""), detail
        ws.send_json({"type": "heartbeat"})  # still served
        assert ws.receive_json()["type"] in ("ping", "state")


def test_health_reports_what_the_start_recovered(tmp_path):
    """Issue "guard" 9: ``/health`` said ``recovered: {episodes: 0}`` after a recovery, because
    the database's opening had already recovered. An episode left running by a dead process
    is closed once, and counted."""
    import socket

    from storage.engine import write_transaction
    from storage.models import Episode
    from storage.schema import open_database

    url = f"sqlite:///{tmp_path}/live.db"
    e = open_database(url)
    dead = f"{socket.gethostname()}:4194303:1"  # a pid above the kernel's maximum
    write_transaction(e, lambda s: s.add(Episode(route="tiny-00", agent="weak", mode="autonomous",
                                                 status="running", owner=dead)))  # fmt: skip
    e.dispose()
    with TestClient(create_app(settings(tmp_path, model=None))) as c:
        assert c.get("/health").json()["recovered"]["episodes"] == 1
        ep = c.get("/api/episodes").json()["episodes"][-1]
        assert ep["status"] == "aborted"
