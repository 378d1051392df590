"""The viser panel against a real live server: it binds where asked (a taken port is an error,
not a silent move), publishes frames, refuses the share tunnel, and its callbacks go through
the same services as the REST routes."""

import socket
import time

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings
from webui.panel import Panel, PanelError


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout: float = 20.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not met in time")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("panel")
    vport = free_port()
    st = Settings(db_url=f"sqlite:///{tmp}/p.db", ui=True, viser_port=vport, trainer_mode="off",
                  routes=["tiny-00"], models_dir=str(tmp / "m"), auto_rounds=False)  # fmt: skip
    with TestClient(create_app(st)) as c:
        lv = c.app.state.live
        wait_for(lambda: lv.loop.latest.get().state == "running")
        yield c, lv, vport


def test_panel_binds_publishes_and_refuses_the_share_tunnel(served):
    c, lv, vport = served
    ui = lv.ui
    assert ui.port == vport
    wait_for(lambda: ui.frames_published > 10)
    assert ui.server.request_share_url() is None
    wait_for(lambda: "km/h" in ui.hud.content and "T " in ui.hud.content)
    wait_for(lambda: len(ui.chart.data[0]) > 2, 5)
    assert 'data-mode="autonomous"' in ui.banner.content


def test_birds_eye_scene_follows_the_world(served):
    _, lv, _ = served
    ui = lv.ui
    wait_for(lambda: len(ui._trail) >= 3, 20)
    snap = lv.loop.latest.get()
    visible = [b for b in ui._boxes if b.visible]
    assert len(ui._boxes) >= len(snap.vehicles) > 0
    assert abs(len(visible) - len(snap.vehicles)) <= 3  # the scene lags the loop by <= 0.2 s
    assert {w for _, _, w in ui._trail} <= {"base", "mobc", "human"}
    assert ui.last_error is None


def test_a_taken_dashboard_port_is_an_error(served):
    _, lv, vport = served
    with pytest.raises(PanelError, match="taken"):
        Panel(lv, port=vport).start()


def test_callbacks_use_the_services(served):
    c, lv, _ = served
    ui = lv.ui
    assert ui.request("release").startswith("refused: cannot release while autonomous")
    assert ui.send_prompt("do a barrel roll").startswith("refused: did not understand")
    assert ui.send_prompt("slow down") == "prompt: 'slow down' -> slow_down"
    wait_for(lambda: c.get("/api/session").json()["mode"] == "prompt")
    assert ui.request("takeover") == "requested: takeover"
    wait_for(lambda: c.get("/api/session").json()["mode"] in ("manual", "deadman"))
    assert ui.start_round().endswith("queued")
    assert ui.start_round() == "a round is already queued or running"
    assert c.get("/api/training/rounds").json()["rounds"][0]["trigger"] == "request"
    assert ui.rollback().startswith("refused")


def test_gauges_desired_path_and_training_tab(served):
    c, lv, _ = served
    ui = lv.ui
    wait_for(lambda: 'data-gauges="1"' in ui.gauges.content)
    assert "P_to" in ui.gauges.content and "uncert." in ui.gauges.content
    snap = lv.loop.latest.get()
    assert len(snap.desired) >= 2  # the desired trajectory is in the snapshot (the scene draws it)
    d0 = snap.desired[0]
    assert abs(d0[0] - snap.x) + abs(d0[1] - snap.y) < 10.0  # it starts at the car
    wait_for(lambda: "| episode | route |" in ui.episodes_md.content, 10)
    wait_for(lambda: any(lbl.startswith("v1 ") for lbl in ui.model_pick.options), 10)
    ui.model_pick.value = next(lbl for lbl in ui.model_pick.options if lbl.startswith("v1 "))
    assert ui.activate_picked().startswith("activated v1")
    assert ui.last_error is None


def test_replay_and_relabel_from_the_panel(served):
    c, lv, _ = served
    ui = lv.ui
    ep = c.get("/api/episodes").json()["episodes"][-1]["id"]
    wait_for(lambda: c.get(f"/api/episodes/{ep}").json()["frames_total"] > 30, 30)
    ui.open_replay(ep)
    assert ui.replay_slider.max >= 29
    ui.replay_slider.value = 20
    md = ui.show_replay()
    assert f"episode **{ep}** frame **20**" in md and "km/h" in md
    ui._step_replay(1)
    assert int(ui.replay_slider.value) == 21
    ui.rl_start.value, ui.rl_end.value = 5, 12
    ui.rl_use_action.value = True
    ui.rl_steer.value, ui.rl_brake.value = -0.4, 0.7
    out = ui.relabel_span()
    assert out.startswith("relabel ") and "enter D_IA as `relabel`" in out, out
    got = c.get(f"/api/episodes/{ep}/relabels").json()["relabels"]
    assert [(r["start"], r["end"], r["action"]) for r in got][-1] == (5, 12, [-0.4, 0.0, 0.7])
    ui.rl_start.value, ui.rl_end.value = 12, 12
    assert ui.relabel_span().startswith("refused: the span")
    ui.replay_slider.value = 20
    assert "relabelled" not in ui.show_replay()
    ui.replay_slider.value = 6
    md = ui.show_replay()
    assert "relabelled" in md or "manual" in md or "prompt" in md


def test_a_share_request_sent_as_a_client_would_opens_no_tunnel(served, monkeypatch):
    """A browser's Share button sends ShareUrlRequest over viser's WebSocket; viser would open
    a public tunnel for it (ViserTunnel) without any check. Sent here as a client sends it: no
    tunnel is built, and the dashboard keeps publishing."""
    import asyncio

    import msgspec
    import viser
    import viser._viser as vv
    import websockets

    _, lv, vport = served
    built = []
    monkeypatch.setattr(vv, "ViserTunnel", lambda *a, **k: built.append(a) or None)
    n0 = lv.ui.frames_published

    async def share() -> None:
        proto = f"viser-v{viser.__version__}"
        async with websockets.connect(f"ws://127.0.0.1:{vport}", subprotocols=[proto]) as ws:
            for _ in range(3):
                await ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
            await asyncio.sleep(1.5)

    asyncio.run(share())
    assert built == [] and lv.ui.server._share_tunnel is None
    wait_for(lambda: lv.ui.frames_published > n0 + 5)


def test_the_banner_says_takeover_requested_once_and_why():
    from webui.panel import _banner

    b = _banner("takeover_requested", True, "p_to")
    assert b.count("TAKEOVER REQUESTED") == 1 and "MOBC ASKS (P_to)" in b
    assert _banner("manual", True).count("TAKEOVER REQUESTED") == 1
    assert "MOBC" not in _banner("takeover_requested", True) and "TAKEOVER" not in _banner(
        "autonomous", False
    )
