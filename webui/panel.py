"""The viser supervision dashboard, in three tabs:

* **Live**: the three camera views, a HUD (mode, speed, instruction, route progress, DS / RC /
  IS, T against its threshold with its three terms, gauges for T, P_to and the uncertainty,
  the model, the tick rate, the frame age and the input latency), a takeover alert (banner
  colour, a notification in every browser, a beep in the teleop page), live charts of T, P_to,
  speed and steer, the hold-to-steer teleop page, take-over buttons and prompt commands; and a
  3D bird's-eye scene (road, route, desired path, ego, traffic, lights, the trail by driver).
* **Training**: the intervention buffer against capacity, start a round, the current round's
  phase / progress / loss, round history charts (validation DS, DA, intervention rate), the
  model list with activate and roll back, the episode list with scores.
* **Replay**: any recorded episode frame by frame (its views, HUD numbers, the ego's ghost and
  trail in the scene), and relabelling a span as "should have intervened" with a corrective
  action or command (``workflow.review``: into D_IA as type ``relabel``, with the reviewer's name).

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

from sim.vocab import VIEWS
from webui.markup import md_text
from webui.replay_tab import ReplayTab
from webui.scene import Scene
from webui.training_tab import TrainingTab
from webui.tunnel import refuse_share_tunnel

PUBLISH_HZ = 15.0
CHART_S = 30.0
"""Seconds of history in the live charts."""
CHART_HZ = 3.0
"""Chart refreshes per second (each sends the whole window)."""
SCENE_HZ = 5.0
"""Bird's-eye scene refreshes per second."""
GAUGE_MAX_UNCERTAINTY = 0.5
"""The uncertainty gauge's full scale (std of the action)."""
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


class Panel(TrainingTab, ReplayTab):
    """The dashboard: its server, the Live tab and the publisher thread; the Training and Replay
    tabs are their own modules."""

    def __init__(self, lv, port: int = 0) -> None:
        # Loopback only, whatever the API binds: browsers reach viser through the API's
        # /dashboard/ (server.dashboard), and viser takes only that proxy (webui.gate).
        self.lv, self.host, self.want_port = lv, "127.0.0.1", port
        self.proxy_secret: str | None = None
        """What the API's dashboard proxy sends to get in (:func:`webui.gate.require_proxy`)."""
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
        self.scene: Scene | None = None
        self.message = ""
        """The last request's outcome, shown under the prompt box."""
        self._model_ids: dict[str, int] = {}
        self._confirm_rejected: int | None = None
        """A rejected version whose activation was asked once: the next press serves it."""
        self._episode_ids: dict[str, int] = {}
        self._alerting = False
        self._notes: dict[int, object] = {}
        """The alert's notification in each browser (updated while the alert lasts)."""
        self._noted = 0.0
        self.last_error: str | None = None
        """The publisher's last error (it keeps publishing)."""

    # -- callbacks (viser's thread pool): requests only --------------------------------------

    def request(self, event: str) -> str:
        from workflow.control import IllegalTransition

        try:
            self.lv.control(event)
            self.message = f"requested: {event}"
        except IllegalTransition as e:
            self.message = f"refused: {e}"
        return self.message

    def send_prompt(self, text: str) -> str:
        from workflow.control import IllegalTransition, UnknownCommand

        try:
            cmd = self.lv.prompt(text)
            self.message = f"prompt: {text!r} -> {cmd}"
        except (UnknownCommand, IllegalTransition) as e:
            self.message = f"refused: {e}"
        return self.message

    # -- building and publishing --------------------------------------------------------------

    def start(self) -> None:
        import rich
        import viser
        import viser.uplot
        from viser import _messages

        from webui.gate import require_proxy

        # viser prints its own URL box even with verbose=False; that URL refuses a browser that
        # does not come through the API (webui.gate), so keep it off the console. rich's
        # capture is per thread: other threads' output is untouched.
        with rich.get_console().capture():
            srv = viser.ViserServer(host=self.host, port=self.want_port, verbose=False)
        try:
            self.proxy_secret = require_proxy(srv)
        except RuntimeError as e:
            raise PanelError(str(e)) from None
        self.port = srv.get_port()
        if self.want_port and self.port != self.want_port:
            srv.stop()
            raise PanelError(f"dashboard port {self.want_port} is taken (viser moved to "
                             f"{self.port}); choose another with --viser-port")  # fmt: skip
        # No public share tunnel from any browser: drop the handler and the method.
        refuse_share_tunnel(srv, _messages, PanelError)
        with contextlib.suppress(TypeError):
            srv.gui.configure_theme(show_share_button=False)
        self.server = srv
        gui = srv.gui
        self.banner = gui.add_html(_banner("loading", False))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Live"):
            self._live_tab(srv)
        with tabs.add_tab("Training"):
            self._training_tab(srv)
        with tabs.add_tab("Replay"):
            self._replay_tab(srv)
        snap = self.lv.loop.latest.get()
        self.scene = Scene(srv)
        self.scene.setup(snap.x, snap.y, snap.heading)
        self._thread.start()

    def _live_tab(self, srv) -> None:
        import viser.uplot

        gui = srv.gui
        blank = np.zeros((144, 256, 3), np.uint8)
        self.views = [gui.add_image(blank, label=v, format="jpeg", jpeg_quality=80)
                      for v in VIEWS]  # fmt: skip
        self.hud = gui.add_markdown("")
        self.gauges = gui.add_html(_gauges(0.0, 0.6, None, None))
        if getattr(self.lv, "settings", None) is not None:
            # Hold-to-steer lives in its own page (keyup events; the 3D camera keys stay
            # viser's): an iframe, so key events never reach the viser client. The dashboard
            # is served by the API (server.dashboard), so the page is on the same origin and
            # its WebSocket carries the same session cookie: no token in any URL.
            gui.add_html('<iframe src="/teleop" style="width:100%;height:300px;border:0" '
                         'title="teleop" allow="gamepad; autoplay"></iframe>')  # fmt: skip
            gui.add_html(
                '<p style="margin:4px 0">Large views on one screen: '
                '<a href="/cockpit" target="_blank" rel="noopener">the cockpit</a></p>'
            )
        with gui.add_folder("Take over"):
            for label, event in (("Take over (manual)", "takeover"),
                                 ("Release to the policy", "release"),
                                 ("Re-arm after a deadman stop", "rearm")):  # fmt: skip
                gui.add_button(label).on_click(lambda _, ev=event: self.request(ev))
            self.prompt_box = gui.add_text("Prompt", "", hint="e.g. take the second exit")
            gui.add_button("Send prompt").on_click(
                lambda _: self.send_prompt(self.prompt_box.value)
            )
            for (label, text), key in zip(BUTTONS, "12345678", strict=True):
                gui.add_button(label, hint=f"prompt: {text}").on_click(
                    lambda _, t=text: self.send_prompt(t)
                )
                # The same as a command (viser's palette) with the hotkey Alt+digit: viser
                # keeps W/A/S/D/Q/E and the arrows for its 3D camera, Ctrl+digit is the
                # browser's.
                gui.add_command(f"Prompt: {label}", description=text, hotkey=key,
                                modifier="alt").on_trigger(lambda _, t=text: self.send_prompt(t))  # fmt: skip
            self.feedback = gui.add_markdown("")
        x = np.zeros(2)
        self.chart = gui.add_uplot(
            (x, x, x, x, x),
            (viser.uplot.Series(label="seconds ago [s]"),
             viser.uplot.Series(label="T", stroke="red"),
             viser.uplot.Series(label="P_to", stroke="blue"),
             viser.uplot.Series(label="speed/10 [m/s]", stroke="green"),
             viser.uplot.Series(label="steer [-1..1]", stroke="orange")),
            title=f"last {CHART_S:.0f} s", aspect=2.0,
            # A plain number axis: uPlot's default x is a timestamp (it showed years).
            scales={"x": viser.uplot.Scale(time=False)},
            axes=(viser.uplot.Axis(label="seconds ago [s]"),
                  viser.uplot.Axis(label="T, P_to, speed/10 [m/s], steer")),
        )  # fmt: skip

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

    def _show(self, s) -> None:  # (workflow.snapshot.Snapshot)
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
        if s.alert and (not self._alerting or now - self._noted >= 1.0):
            self._notify(s)  # raised, or its figures refreshed once a second
        elif not s.alert and self._alerting:
            self._clear_notes()  # T fell back: the notification goes with the alert
        self._alerting = s.alert
        lat = "" if s.latency_ms is None else f" · input latency ~{s.latency_ms:.0f} ms"
        if s.speed_capped:
            lat += " · **slow link: speed capped**"
        progress = 0.0
        session = self.lv.loop.session
        if session is not None and s.state == "running":
            with contextlib.suppress(Exception):  # a session being replaced: next frame
                progress = 100.0 * min(1.0, session.world.plan_q.s / session.route.plan.length)
        with srv.atomic():
            self.banner.content = _banner(s.mode, s.alert, s.request)
            if s.views is not None:
                for h, img in zip(self.views, s.views, strict=True):
                    h.image = img
            self.gauges.content = _gauges(s.T, thr, s.p_to, s.uncertainty)
            stats = self.lv.loop.stats
            amber = (
                f'<span data-overload="1" style="background:#f0a020;color:#000;padding:2px 6px">'
                f"overloaded: {100 * stats.overrun_share():.0f} % of ticks late</span>  \n"
                if stats.overloaded else ""
            )  # fmt: skip
            self.hud.content = amber + (
                f"**{s.speed * 3.6:.0f} km/h** · route **{s.route}** {progress:.0f} % "
                f"({s.state}, frame {s.frame}) · {s.instruction}  \n"
                f"DS **{s.ds:.1f}** · RC {s.rc:.1f} · IS {s.is_:.2f} · infractions {s.infractions}  \n"
                f"T **{s.T:.2f}** / {thr:.2f} (obstacle {o:.2f}, path {pth:.2f}, state {st:.2f}) · "
                f"P_to **{p_to}** · uncertainty {unc}  \n"
                f"model {md_text(s.model or 'base agent alone')} · "
                f"{self.lv.loop.stats.rate_hz:.1f} Hz · frame age {age_ms:.0f} ms{lat}"
            )
            self.feedback.content = md_text(self.message)
            if now - self._last_chart >= 1.0 / CHART_HZ and len(self._hist) >= 2:
                self._last_chart = now
                a = np.asarray(self._hist, dtype=np.float64)
                a[:, 0] -= a[-1, 0]  # seconds ago: the newest sample at 0
                self.chart.data = tuple(a[:, i] for i in range(a.shape[1]))
        if self.scene is not None and s.state == "running":
            self.scene.follow_ego(s.x, s.y, s.heading)
        if now - self._last_scene >= 1.0 / SCENE_HZ:
            self._last_scene = now
            self._show_scene(s)
        if now - self._last_slow >= 2.0:  # database reads: every 2 s, off the loop thread
            self._last_slow = now
            self._show_training()

    def _notify(self, s) -> None:
        """The takeover alert as a notification in every connected browser."""
        o, p, st = s.t_terms
        why = {"p_to": f"MOBC asks: P_to {s.p_to or 0:.2f}",
               "uncertainty": f"MOBC asks: uncertainty {s.uncertainty or 0:.3f}"}.get(
            s.request or "", f"T = {s.T:.2f} (obstacle {o:.2f}, path {p:.2f}, state {st:.2f})")  # fmt: skip
        body = f"{why} at {s.speed * 3.6:.0f} km/h on {s.route}"
        self._noted = time.monotonic()
        for cid, client in self.server.get_clients().items():
            with contextlib.suppress(Exception):  # a browser that just left
                note = self._notes.get(cid)
                if note is None:
                    self._notes[cid] = client.add_notification(
                        "TAKEOVER REQUESTED", body, color="red", auto_close_seconds=None)  # fmt: skip
                else:
                    note.body = body  # the figures now, not the ones that raised it

    def _clear_notes(self) -> None:
        for note in self._notes.values():
            with contextlib.suppress(Exception):
                note.remove()
        self._notes.clear()

    # -- the bird's-eye scene -----------------------------------------------------------------

    def _show_scene(self, s) -> None:
        if self.scene is None:
            return
        who = (
            "human"
            if s.mode in ("manual", "prompt", "deadman")
            else ("mobc" if (s.p_to or 0.0) > 0.5 else "base")
        )
        session = self.lv.loop.session  # read once: the loop may replace it
        s_now = None
        if session is not None and s.state == "running":
            with contextlib.suppress(Exception):  # a session being replaced: next frame
                s_now = float(session.world.plan_q.s)
        self.scene.update(s, session, who, s_now)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.server is not None:
            self.server.stop()


def _gauges(T: float, thr: float, p_to: float | None, unc: float | None) -> str:
    """Bars for T (with the threshold marked), P_to and the uncertainty."""

    def bar(
        label: str, v: float | None, full: float, colour: str, mark: float | None = None
    ) -> str:
        w = 0.0 if v is None else 100.0 * min(max(v / full, 0.0), 1.0)
        txt = "-" if v is None else f"{v:.2f}"
        m = ("" if mark is None else
             f'<div style="position:absolute;left:{100 * mark / full:.1f}%;top:-2px;bottom:-2px;'
             'width:2px;background:#000"></div>')  # fmt: skip
        return (f'<div style="display:flex;align-items:center;gap:6px;font-size:12px">'
                f'<span style="width:80px">{label} {txt}</span><div style="flex:1;height:10px;'
                f'background:#ddd;position:relative;border-radius:3px"><div style="width:{w:.1f}%;'
                f'height:100%;background:{colour};border-radius:3px"></div>{m}</div></div>')  # fmt: skip

    full_t = max(2.0 * thr, 1.0)
    return ('<div data-gauges="1">'
            + bar("T", T, full_t, "#c62828" if thr < T else "#2e7d32", thr)
            + bar("P_to", p_to, 1.0, "#1565c0", 0.5)
            + bar("uncert.", unc, GAUGE_MAX_UNCERTAINTY, "#6a1b9a") + "</div>")  # fmt: skip


def _banner(mode: str, alert: bool, request: str | None = None) -> str:
    colours = {"autonomous": "#2e7d32", "takeover_requested": "#c62828", "manual": "#1565c0",
               "prompt": "#6a1b9a", "deadman": "#c62828", "loading": "#555"}  # fmt: skip
    c = "#c62828" if alert else colours.get(mode, "#555")
    text = mode.replace("_", " ").upper()
    if alert and mode != "takeover_requested":  # that mode says it already
        text += " · TAKEOVER REQUESTED"
    if alert and request:
        text += f" · MOBC ASKS ({ {'p_to': 'P_to'}.get(request, request) })"
    return (f'<div style="background:{c};color:white;padding:6px 10px;border-radius:6px;'
            f'font-weight:bold;font-size:18px" data-mode="{mode}">{text}</div>')  # fmt: skip
