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

pytestmark = pytest.mark.server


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
                  routes=["tiny-00"], models_dir=str(tmp / "m"), auto_rounds=False,
                  allowed_hosts=["testserver"])  # fmt: skip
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
    # Honest axes (issue "cockpit" 3): numbers, not uPlot's default timestamps (it showed
    # years for round numbers); the live chart counts seconds ago, its newest sample at 0.
    assert ui.history.scales["x"] == {"time": False} and ui.chart.scales["x"] == {"time": False}
    assert ui.chart.data[0][-1] == 0.0 and ui.chart.data[0][0] < 0.0
    assert ui.history.axes[0]["label"] == "round"
    assert 'data-mode="autonomous"' in ui.banner.content
    # Overload turns the HUD amber (issue "cockpit" 8), and it clears with the late ticks.
    st = lv.loop.stats

    def ticks(late: bool, n: int) -> None:  # a minute of this machine's ticks, as we say
        now = time.monotonic()
        st.recent.extend((now + i * 1e-4, late) for i in range(n))

    st.recent.clear()
    ticks(False, 900)  # on time (the real ticks beside them may be late on a busy machine)
    wait_for(lambda: 'data-overload="1"' not in ui.hud.content, 5)
    ticks(True, 300)
    wait_for(lambda: 'data-overload="1"' in ui.hud.content, 5)
    st.recent.clear()
    ticks(False, 900)
    wait_for(lambda: 'data-overload="1"' not in ui.hud.content, 5)


def test_birds_eye_scene_follows_the_world(served):
    _, lv, _ = served
    ui = lv.ui
    wait_for(lambda: len(ui.scene.trail) >= 3, 20)
    snap = lv.loop.latest.get()
    visible = [b for b in ui.scene.boxes if b.visible]
    assert len(ui.scene.boxes) >= len(snap.vehicles) > 0
    assert abs(len(visible) - len(snap.vehicles)) <= 3  # the scene lags the loop by <= 0.2 s
    assert {w for _, _, w in ui.scene.trail} <= {"base", "mobc", "human"}
    assert ui.last_error is None


def test_user_text_never_reaches_the_markdown_as_html(served):
    """Issue "guard" 2: a prompt such as ``<iframe srcdoc="<script>..."> stop`` was rendered as
    HTML by the panel's markdown (viser renders raw HTML). What the panel shows of it is the
    escaped text; our own markdown around it still renders."""
    from webui.markup import md_text

    _, lv, _ = served
    ui = lv.ui
    evil = '<iframe srcdoc="<script>parent.hacked=1</script>"></iframe> **boom** barrel roll'
    assert ui.send_prompt(evil).startswith("refused")  # not a command: echoed in the refusal
    wait_for(lambda: "iframe" in ui.feedback.content, 5)
    shown = ui.feedback.content
    assert "<" not in shown and "&lt;iframe" in shown and "\\*\\*boom" in shown, shown
    assert md_text("a_b <b>") == "a\\_b &lt;b&gt;"
    assert "<" not in md_text("</div><script>x</script>")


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
    first = ui.start_round()
    assert first.startswith("round ") and first.endswith("queued"), first
    rid = first.split()[1]
    assert ui.start_round() == f"refused: round {rid} is already queued"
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
    wait_for(lambda: "| episode | station | route |" in ui.episodes_md.content, 10)
    wait_for(lambda: "| station\\-1 |" in ui.episodes_md.content, 10)  # its station, escaped
    wait_for(lambda: "lineage: v1 (pi0)" in ui.training.content, 10)  # the served model's
    wait_for(lambda: any(lbl.startswith("v1 ") for lbl in ui.model_pick.options), 10)
    ui.model_pick.value = next(lbl for lbl in ui.model_pick.options if lbl.startswith("v1 "))
    assert ui.activate_picked().startswith("activated v1")
    assert ui.last_error is None


def test_the_replay_tab_opens_on_a_recorded_episode(served):
    """Not on the one still being recorded (a newcomer's trial found it opened there)."""
    _, lv, _ = served
    ui = lv.ui
    wait_for(lambda: any("· finished" in o for o in ui.replay_pick.options), 120)
    wait_for(lambda: "· finished" in ui.replay_pick.value, 10)
    assert any("· running" in o for o in ui.replay_pick.options)  # the live one is listed too


def test_activating_a_rejected_model_asks_first(served):
    from storage import registry
    from storage.engine import write_transaction

    _, lv, _ = served
    ui = lv.ui
    rec1 = registry.get(lv.engine, 1)
    v2 = write_transaction(lv.engine, lambda s: registry.register_in(
        s, rec1.checkpoint_path, rec1.sha256, rec1.config, role="candidate", parent_id=1))  # fmt: skip
    registry.set_status(lv.engine, v2, "rejected")
    wait_for(lambda: any(lbl.startswith(f"v{v2} ") for lbl in ui.model_pick.options), 10)
    ui.model_pick.value = next(lbl for lbl in ui.model_pick.options if lbl.startswith(f"v{v2} "))
    assert "press Activate again" in ui.activate_picked()
    assert registry.active(lv.engine).id == 1
    assert ui.activate_picked().startswith(f"activated v{v2}")
    assert registry.active(lv.engine).id == v2
    registry.promote(lv.engine, 1, reason="activate")  # the module's server serves v1 again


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
    # The Replay tab offers the episode as a video: the link is the API's MP4.
    assert f"(/api/episodes/{ep}/video.mp4)" in md
    r = c.get(f"/api/episodes/{ep}/video.mp4", timeout=120)
    assert r.status_code == 200 and r.headers["content-type"] == "video/mp4"
    assert r.content[4:8] == b"ftyp"  # an MP4 file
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
    # Frame 6 is in the span: relabelled when nobody corrected it live, else what it was.
    live_iv = next(f["intervention"] for f in c.get(f"/api/episodes/{ep}").json()["frames"]
                   if f["index"] == 6)  # fmt: skip
    ui.replay_slider.value = 6
    md = ui.show_replay()
    want = "none · relabelled" if live_iv == "none" else live_iv
    assert f"intervention **{want}**" in md, (live_iv, md)


def _send_share_requests(port: int, headers: dict | None = None) -> None:
    """What a browser's Share button sends: ShareUrlRequest over viser's WebSocket (3 times).
    ``headers``: the panel's viser takes only its proxy (webui.gate), so the test sends what
    the proxy sends, to reach the share refusal itself."""
    import asyncio

    import msgspec
    import viser
    import websockets

    async def share() -> None:
        proto = f"viser-v{viser.__version__}"
        uri = f"ws://127.0.0.1:{port}"
        async with websockets.connect(
            uri, subprotocols=[proto], additional_headers=headers or {}
        ) as ws:
            for _ in range(3):
                await ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
            await asyncio.sleep(1.5)

    asyncio.run(share())


class _FakeTunnel:
    """Stands in for viser's ViserTunnel (no network): records that one was built."""

    built: list = []

    def __init__(self, *a, **k) -> None:
        _FakeTunnel.built.append(a)

    def get_status(self) -> str:
        return "failed"

    def __getattr__(self, name):  # on_connect, on_disconnect, ...: no-ops
        return lambda *a, **k: (lambda f: f) if name.startswith("on_") else None


@pytest.fixture
def fake_tunnel(monkeypatch):
    import viser._viser as vv

    _FakeTunnel.built = []
    monkeypatch.setattr(vv, "ViserTunnel", _FakeTunnel)
    return _FakeTunnel


def test_a_share_request_builds_a_tunnel_on_a_plain_viser_server(fake_tunnel):
    """The positive control: the very message the next test sends does build a tunnel on a
    viser server without the panel's refusal, so that test's 'no tunnel' can fail."""
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        _send_share_requests(srv.get_port())
        wait_for(lambda: fake_tunnel.built, 5)
    finally:
        srv.stop()


def test_a_share_request_sent_as_a_client_would_opens_no_tunnel(served, fake_tunnel):
    """A browser's Share button sends ShareUrlRequest over viser's WebSocket; viser would open
    a public tunnel for it (ViserTunnel) without any check. Sent here as a client sends it: no
    tunnel is built, and the dashboard keeps publishing."""
    _, lv, vport = served
    from webui.gate import PROXY_HEADER

    n0 = lv.ui.frames_published
    _send_share_requests(vport, {PROXY_HEADER: lv.ui.proxy_secret})
    assert fake_tunnel.built == [] and lv.ui.server._share_tunnel is None
    assert lv.ui.server.request_share_url() is None
    wait_for(lambda: lv.ui.frames_published > n0 + 5)


@pytest.mark.parametrize("where", ["handled under another message", "no unregister_handler"])
def test_the_panel_does_not_start_when_the_share_hook_is_missing(served, monkeypatch, where):
    """A viser release that moves the hook the refusal needs: the dashboard refuses to start
    (loudly), rather than start with a working Share button; its port is freed."""
    import viser._messages as vm
    from viser.infra import _infra

    _, lv, _ = served
    cls = _infra.WebsockMessageHandler
    if where == "handled under another message":
        renamed = type("ShareUrlRequested", (vm.ShareUrlRequest,), {})
        real = cls.register_handler

        def register(self, message_cls, callback):
            real(self, renamed if message_cls is vm.ShareUrlRequest else message_cls, callback)

        monkeypatch.setattr(cls, "register_handler", register)
    else:
        monkeypatch.delattr(cls, "unregister_handler")
    port = free_port()
    with pytest.raises(PanelError, match="cannot refuse viser's share tunnel"):
        Panel(lv, port=port).start()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))  # the half-started server let go of it


def test_the_banner_says_takeover_requested_once_and_why():
    from webui.panel import _banner

    b = _banner("takeover_requested", True, "p_to")
    assert b.count("TAKEOVER REQUESTED") == 1 and "MOBC ASKS (P_to)" in b
    assert _banner("manual", True).count("TAKEOVER REQUESTED") == 1
    assert "MOBC" not in _banner("takeover_requested", True) and "TAKEOVER" not in _banner(
        "autonomous", False
    )
