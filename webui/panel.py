"""The viser dashboard (the dashboard issue builds the rest on it): the three live camera views,
a HUD (mode, speed, instruction, DS / RC / IS, T against its threshold with its three terms,
P_to, the model, the tick rate, the frame age), live charts, the hold-to-steer teleop page,
prompt commands, and a training panel (intervention buffer against capacity, start a round,
model activation and roll back).

It never steps the world: it gets the live server (``server.live.LiveServer``) and reads the
latest snapshot from a publisher thread (latest wins: viser replaces a stale image in its send
buffer with the newer one, so a slow browser gets the newest frame, not a backlog). Callbacks
run on viser's thread pool and only *request*, through the same services the REST routes call
(``LiveServer.control``, ``.prompt``, ``.request_round``).

Security: viser binds where we say (loopback by default) and its Share button asks the server
to open a public tunnel without any check; that request is refused here, server-side.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque

import numpy as np

PUBLISH_HZ = 15.0
CHART_S = 30.0
"""Seconds of history in the live charts."""
CHART_HZ = 3.0
"""Chart refreshes per second (each sends the whole window)."""
SCENE_HZ = 5.0
"""Bird's-eye scene refreshes per second."""
DRIVER_COLOURS = {"base": (120, 120, 120), "mobc": (30, 110, 255), "human": (255, 60, 60)}
"""The driven trajectory's colour by who drove: the base agent (P_to <= 0.5), MOBC-gated
(P_to > 0.5, MOBC's action weighs more in eq. 4), the supervisor."""
LIGHT_COLOURS = {"red": (230, 30, 30), "yellow": (240, 200, 0), "green": (30, 200, 60)}
BUTTONS = (
    ("Lane left", "change to the left lane"),
    ("Lane right", "change to the right lane"),
    ("Slow down", "slow down"),
    ("Stop", "stop"),
    ("Next left", "turn left at the next intersection"),
    ("Next right", "turn right at the next intersection"),
    ("Straight", "go straight"),
    ("Take exit", "take the exit"),
)
"""Prompt shortcuts: (button, the command text the parser understands)."""


class PanelError(RuntimeError):
    """The dashboard cannot start (its port is taken, ...)."""


class Panel:
    def __init__(self, lv, host: str = "127.0.0.1", port: int = 8080) -> None:  # noqa: ANN001
        self.lv, self.host, self.want_port = lv, host, port
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish, name="ui-publisher", daemon=True)
        self.server = None
        self.port: int | None = None
        self.frames_published = 0
        n = int(CHART_S * PUBLISH_HZ)
        self._hist: deque[tuple[float, float, float, float, float]] = deque(maxlen=n)
        self._last_chart = 0.0
        self._last_slow = 0.0
        self._last_scene = 0.0
        self._scene_episode = -1
        self._boxes: list = []
        self._trail: list[tuple[float, float, str]] = []
        self._ego_prev: np.ndarray | None = None
        self.message = ""
        """The last request's outcome, shown under the prompt box."""
        self.last_error: str | None = None
        """The publisher's last error (it keeps publishing)."""

    # -- callbacks (viser's thread pool): requests only --------------------------------------

    def request(self, event: str) -> str:
        from server.control import IllegalTransition

        try:
            self.lv.control(event)
            self.message = f"requested: {event}"
        except IllegalTransition as e:
            self.message = f"refused: {e}"
        return self.message

    def send_prompt(self, text: str) -> str:
        from server.control import IllegalTransition, UnknownCommand

        try:
            cmd = self.lv.prompt(text)
            self.message = f"prompt: {text!r} -> {cmd}"
        except (UnknownCommand, IllegalTransition) as e:
            self.message = f"refused: {e}"
        return self.message

    def start_round(self) -> str:
        if self.lv.open_rounds():
            self.message = "a round is already queued or running"
        else:
            rid = self.lv.request_round("request")
            self.message = f"round {rid} queued"
        return self.message

    def rollback(self) -> str:
        from storage import registry

        try:
            vid = self.lv.rollback()
        except registry.RegistryError as e:
            self.message = f"refused: {str(e).strip(chr(39))}"
            return self.message
        self.message = f"rolled back: v{vid} is active"
        return self.message

    # -- building and publishing --------------------------------------------------------------

    def start(self) -> None:
        import viser
        import viser.uplot
        from viser import _messages

        srv = viser.ViserServer(host=self.host, port=self.want_port, verbose=False)
        self.port = srv.get_port()
        if self.want_port and self.port != self.want_port:
            srv.stop()
            raise PanelError(f"dashboard port {self.want_port} is taken (viser moved to "
                             f"{self.port}); choose another with --viser-port")  # fmt: skip
        # No public share tunnel from any browser: drop the handler and the method.
        with contextlib.suppress(AssertionError, AttributeError):
            srv._websock_server.unregister_handler(_messages.ShareUrlRequest)
        srv.request_share_url = lambda *a, **k: None  # type: ignore[method-assign]
        self.server = srv
        blank = np.zeros((144, 256, 3), np.uint8)
        gui = srv.gui
        self.banner = gui.add_html(_banner("loading", False))
        self.views = [gui.add_image(blank, label=v, format="jpeg", jpeg_quality=80)
                      for v in ("left", "middle", "right")]  # fmt: skip
        self.hud = gui.add_markdown("")
        settings = getattr(self.lv, "settings", None)
        if settings is not None:
            # Hold-to-steer lives in its own page (keyup events; the 3D camera keys stay
            # viser's): an iframe, so key events never reach the viser client. The browser
            # reaches the API where it reaches the dashboard; a token (if any) goes along:
            # whoever can open this dashboard on its loopback can supervise.
            host = "127.0.0.1" if settings.host in ("0.0.0.0", "::", "") else settings.host
            tok = settings.api_token.get_secret_value() if settings.api_token else None
            src = f"http://{host}:{settings.port}/teleop" + (f"?token={tok}" if tok else "")
            gui.add_html(f'<iframe src="{src}" style="width:100%;height:260px;border:0" '
                         'title="teleop"></iframe>')  # fmt: skip
        with gui.add_folder("Take over"):
            for label, event in (("Take over (manual)", "takeover"),
                                 ("Release to the policy", "release"),
                                 ("Re-arm after a deadman stop", "rearm")):  # fmt: skip
                gui.add_button(label).on_click(lambda _, ev=event: self.request(ev))
            self.prompt_box = gui.add_text("Prompt", "", hint="e.g. take the second exit")
            gui.add_button("Send prompt").on_click(
                lambda _: self.send_prompt(self.prompt_box.value)
            )
            for label, text in BUTTONS:
                gui.add_button(label).on_click(lambda _, t=text: self.send_prompt(t))
            self.feedback = gui.add_markdown("")
        x = np.zeros(2)
        self.chart = gui.add_uplot(
            (x, x, x, x, x),
            (viser.uplot.Series(label="t [s]"), viser.uplot.Series(label="T", stroke="red"),
             viser.uplot.Series(label="P_to", stroke="blue"),
             viser.uplot.Series(label="speed/10 [m/s]", stroke="green"),
             viser.uplot.Series(label="steer", stroke="orange")),
            title=f"last {CHART_S:.0f} s", aspect=2.0,
        )  # fmt: skip
        self._scene_setup(srv)
        with gui.add_folder("Training"):
            self.buffer = gui.add_progress_bar(0.0)
            self.training = gui.add_markdown("")
            gui.add_button("Start training round").on_click(lambda _: self.start_round())
            gui.add_button("Roll back the model").on_click(lambda _: self.rollback())
        self._thread.start()

    def _publish(self) -> None:
        tick = -1
        period = 1.0 / PUBLISH_HZ
        while not self._stop.is_set():
            s = self.lv.loop.latest.wait_newer(tick, 0.5)
            if s.tick == tick:
                continue
            tick = s.tick
            try:
                self._show(s)
            except Exception as e:  # noqa: BLE001  (a browser hiccup must not stop the publisher)
                self.last_error = f"{type(e).__name__}: {e}"
            self.frames_published += 1
            self._stop.wait(period / 2)

    def _show(self, s) -> None:  # noqa: ANN001  (server.loop.Snapshot)
        srv = self.server
        assert srv is not None
        now = time.monotonic()
        age_ms = (now - s.wall) * 1e3
        steer = s.a_exec[0] if s.a_exec else 0.0
        self._hist.append((s.t, s.T, s.p_to if s.p_to is not None else 0.0, s.speed / 10, steer))
        thr = getattr(getattr(self.lv, "settings", None), "threshold", 0.6)
        o, pth, st = s.t_terms
        p_to = f"{s.p_to:.2f}" if s.p_to is not None else "-"
        unc = f"{s.uncertainty:.3f}" if s.uncertainty is not None else "-"
        with srv.atomic():
            self.banner.content = _banner(s.mode, s.alert)
            if s.views is not None:
                for h, img in zip(self.views, s.views, strict=True):
                    h.image = img
            self.hud.content = (
                f"**{s.speed * 3.6:.0f} km/h** · route **{s.route}** ({s.state}, frame {s.frame}) · "
                f"{s.instruction}  \n"
                f"DS **{s.ds:.1f}** · RC {s.rc:.1f} · IS {s.is_:.2f} · infractions {s.infractions}  \n"
                f"T **{s.T:.2f}** / {thr:.2f} (obstacle {o:.2f}, path {pth:.2f}, state {st:.2f}) · "
                f"P_to **{p_to}** · uncertainty {unc}  \n"
                f"model {s.model or 'base agent alone'} · "
                f"{self.lv.loop.stats.rate_hz:.1f} Hz · frame age {age_ms:.0f} ms"
            )
            self.feedback.content = self.message
            if now - self._last_chart >= 1.0 / CHART_HZ and len(self._hist) >= 2:
                self._last_chart = now
                a = np.asarray(self._hist, dtype=np.float64)
                self.chart.data = tuple(a[:, i] for i in range(a.shape[1]))
        if now - self._last_scene >= 1.0 / SCENE_HZ:
            self._last_scene = now
            self._show_scene(s)
        if now - self._last_slow >= 2.0:  # database reads: every 2 s, off the loop thread
            self._last_slow = now
            self._show_training()

    # -- the bird's-eye scene -----------------------------------------------------------------

    def _scene_setup(self, srv) -> None:  # noqa: ANN001
        srv.scene.set_up_direction("+z")
        self.follow = srv.gui.add_checkbox("Camera follows the ego", True)

        @srv.on_client_connect
        def _(client) -> None:  # noqa: ANN001  (a new browser starts above and behind the ego)
            s = self.lv.loop.latest.get()
            client.camera.look_at = (s.x, s.y, 0.0)
            client.camera.position = (s.x - 30.0 * np.cos(s.heading),
                                      s.y - 30.0 * np.sin(s.heading), 35.0)  # fmt: skip

    def _draw_route(self, srv) -> None:  # noqa: ANN001
        """The road (lane edges) and the planned route: static per episode."""
        session = self.lv.loop.session  # read once: the loop may replace it
        if session is None:
            return
        net = session.world.road.network
        segs = []
        for a in net.graph:
            for b in net.graph[a]:
                for lane in net.graph[a][b]:
                    n = max(2, int(lane.length / 4.0) + 1)
                    ss = np.linspace(0.0, lane.length, n)
                    for side in (-0.5, 0.5):
                        w = side * lane.width_at(0.0)
                        pts = np.array([lane.position(x, w) for x in ss])
                        segs += [(p, q) for p, q in zip(pts[:-1], pts[1:], strict=True)]
        if segs:
            arr = np.array([[[p[0], p[1], 0.0], [q[0], q[1], 0.0]] for p, q in segs], np.float32)
            srv.scene.add_line_segments("/road", arr, (200, 200, 200), thickness=0.15)
        path = np.asarray(session.route.plan.points, np.float32)
        if len(path) >= 2:
            p3 = np.concatenate([path[:, :2], np.full((len(path), 1), 0.05, np.float32)], 1)
            srv.scene.add_line_segments("/plan", np.stack([p3[:-1], p3[1:]], 1), (255, 200, 0),
                                        thickness=0.4)  # fmt: skip
        self._trail = []

    def _show_scene(self, s) -> None:  # noqa: ANN001
        import viser.transforms as tf

        srv = self.server
        if s.episode != self._scene_episode and s.state == "running":
            self._scene_episode = s.episode
            self._draw_route(srv)
        who = (
            "human"
            if s.mode in ("manual", "prompt", "deadman")
            else ("mobc" if (s.p_to or 0.0) > 0.5 else "base")
        )
        if s.state == "running" and (
            not self._trail
            or np.hypot(s.x - self._trail[-1][0], s.y - self._trail[-1][1]) > 1.0
            or self._trail[-1][2] != who
        ):
            self._trail.append((s.x, s.y, who))  # a point per metre driven, or a new driver
        with srv.atomic():
            srv.scene.add_box("/ego", color=(0, 200, 255), dimensions=(5.0, 2.0, 1.6),
                              position=(s.x, s.y, 0.8),
                              wxyz=tf.SO3.from_z_radians(s.heading).wxyz)  # fmt: skip
            for i, (x, y, h, ln, wd) in enumerate(s.vehicles):
                if i >= len(self._boxes):
                    self._boxes.append(srv.scene.add_box(
                        f"/traffic/{i}", color=(170, 170, 170), dimensions=(ln, wd, 1.5)))  # fmt: skip
                b = self._boxes[i]
                b.position, b.wxyz, b.visible = (x, y, 0.75), tf.SO3.from_z_radians(h).wxyz, True
            for b in self._boxes[len(s.vehicles) :]:
                b.visible = False
            for i, (x, y, st) in enumerate(s.lights):
                srv.scene.add_icosphere(f"/lights/{i}", radius=0.8, color=LIGHT_COLOURS[st],
                                        position=(x, y, 3.0))  # fmt: skip
            if len(self._trail) >= 2:
                t = self._trail
                pts = np.array([[[a[0], a[1], 0.1], [b[0], b[1], 0.1]]
                                for a, b in zip(t[:-1], t[1:], strict=True)], np.float32)  # fmt: skip
                cols = np.array([[DRIVER_COLOURS[b[2]]] * 2 for b in t[1:]], np.uint8)
                srv.scene.add_line_segments("/trail", pts, cols, thickness=0.6)
        ego = np.array([s.x, s.y, 0.0])
        if self.follow.value and self._ego_prev is not None:
            # Follow by translation: the user's orbit (the camera's offset) is kept.
            d = ego - self._ego_prev
            for client in srv.get_clients().values():
                cam = client.camera
                cam.position = tuple(np.asarray(cam.position) + d)
                cam.look_at = tuple(np.asarray(cam.look_at) + d)
        self._ego_prev = ego

    def _show_training(self) -> None:
        lv = self.lv
        cap = lv.trigger.cfg.capacity
        try:
            n = lv.new_intervention_frames()
            opened = lv.open_rounds()
        except Exception:  # noqa: BLE001  (a busy database: next time)
            return
        self.buffer.value = min(100.0, 100.0 * n / max(cap, 1))
        self.training.content = (
            f"intervention frames since the last round: **{n}** / {cap} · "
            f"{'a round is queued or running' if opened else 'no round running'} · "
            f"serving {'v' + str(lv.loop.served_version()) if lv.loop.served_version() else 'no model'}"
        )

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.server is not None:
            self.server.stop()


def _banner(mode: str, alert: bool) -> str:
    colours = {"autonomous": "#2e7d32", "takeover_requested": "#c62828", "manual": "#1565c0",
               "prompt": "#6a1b9a", "deadman": "#c62828", "loading": "#555"}  # fmt: skip
    c = "#c62828" if alert else colours.get(mode, "#555")
    text = mode.replace("_", " ").upper() + (" · TAKEOVER REQUESTED" if alert else "")
    return (f'<div style="background:{c};color:white;padding:6px 10px;border-radius:6px;'
            f'font-weight:bold;font-size:18px" data-mode="{mode}">{text}</div>')  # fmt: skip
