"""The viser dashboard, minimal for now (the dashboard issue builds on it): the three live camera
views, the mode and the HUD numbers, and buttons to take over, release and re-arm.

It never steps the world: it gets the live server (``server.live.LiveServer``) and reads the
latest snapshot from a publisher thread (latest wins: viser replaces a stale image in its send
buffer with the newer one, so a slow browser gets the newest frame, not a backlog). Button
callbacks run on viser's thread pool and only *request* (``ControlEvents``).

Security: viser binds where we say (loopback by default) and its Share button asks the server
to open a public tunnel without any check; that request is refused here, server-side.
"""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np

PUBLISH_HZ = 15.0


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

    def start(self) -> None:
        import viser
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
        self.mode = gui.add_markdown("**loading**")
        self.views = [gui.add_image(blank, label=v, format="jpeg", jpeg_quality=80)
                      for v in ("left", "middle", "right")]  # fmt: skip
        self.hud = gui.add_markdown("")
        api = getattr(self.lv, "settings", None)
        if api is not None:
            # Hold-to-steer lives in its own page (keyup events; the 3D camera keys stay
            # viser's): an iframe, so key events never reach the viser client.
            # The browser reaches the API where it reaches the dashboard; a token (if any) goes
            # along: whoever can open this dashboard on its loopback can supervise.
            host = "127.0.0.1" if api.host in ("0.0.0.0", "::", "") else api.host
            tok = api.api_token.get_secret_value() if api.api_token else None
            src = f"http://{host}:{api.port}/teleop" + (f"?token={tok}" if tok else "")
            gui.add_html(f'<iframe src="{src}" style="width:100%;height:260px;border:0" '
                         'title="teleop"></iframe>')  # fmt: skip
        b_take = gui.add_button("Take over (manual)")
        b_rel = gui.add_button("Release to the policy")
        b_arm = gui.add_button("Re-arm after a deadman stop")
        ctl = self.lv.controls
        b_take.on_click(lambda _: ctl.request("takeover"))
        b_rel.on_click(lambda _: ctl.request("release"))
        b_arm.on_click(lambda _: ctl.request("rearm"))
        self._thread.start()

    def _publish(self) -> None:
        tick = -1
        period = 1.0 / PUBLISH_HZ
        while not self._stop.is_set():
            s = self.lv.loop.latest.wait_newer(tick, 0.5)
            if s.tick == tick:
                continue
            tick = s.tick
            srv = self.server
            assert srv is not None
            age_ms = (time.monotonic() - s.wall) * 1e3
            alert = " · **TAKEOVER REQUESTED**" if s.mode == "takeover_requested" else ""
            with srv.atomic():
                self.mode.content = f"### {s.mode.upper().replace('_', ' ')}{alert}"
                if s.views is not None:
                    for h, img in zip(self.views, s.views, strict=True):
                        h.image = img
                p_to = f"{s.p_to:.2f}" if s.p_to is not None else "-"
                self.hud.content = (
                    f"route **{s.route}** · {s.state} · frame {s.frame}  \n"
                    f"speed **{s.speed * 3.6:.0f} km/h** · T {s.T:.2f} · P_to {p_to} · "
                    f"model {s.model or 'base alone'}  \n"
                    f"DS {s.ds:.1f} · RC {s.rc:.1f} · IS {s.is_:.2f} · {s.instruction}  \n"
                    f"frame age {age_ms:.0f} ms"
                )
            self.frames_published += 1
            self._stop.wait(period / 2)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.server is not None:
            self.server.stop()
