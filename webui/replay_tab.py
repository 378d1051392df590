"""The dashboard's Replay tab: any recorded episode frame by frame (its views, HUD numbers, the
ego's ghost and trail in the scene), and relabelling a span as "should have intervened"
(``workflow.review``). A part of :class:`webui.panel.Panel`."""

from __future__ import annotations

import numpy as np

from sim.vocab import VIEWS
from webui.markup import md_text
from webui.scene import DRIVER_COLOURS


class ReplayTab:
    """The Replay tab's widgets and callbacks (mixed into :class:`webui.panel.Panel`, whose
    state it shares)."""

    def open_replay(self, episode_id: int | None = None) -> None:
        from workflow.review import episode_track

        ep = episode_id if episode_id is not None else self._episode_ids.get(self.replay_pick.value)
        if ep is None:
            return
        track = episode_track(self.lv.engine, ep)
        self.replay_episode, self.replay_track = ep, track
        if not track:
            self.replay_md.content = f"episode {ep} has no recorded frames yet"
            return
        self.replay_slider.max = max(1, len(track) - 1)
        self.replay_slider.value = 0
        pts = np.array([[[a[1], a[2], -0.15], [b[1], b[2], -0.15]]
                        for a, b in zip(track[:-1], track[1:], strict=True)], np.float32)  # fmt: skip
        if len(pts):
            cols = np.array([[DRIVER_COLOURS[b[3]]] * 2 for b in track[1:]], np.uint8)
            self._replay_trail = self.server.scene.add_line_segments(
                "/world/replay/trail",
                pts,
                cols,
                thickness=0.4,
                visible=bool(self.replay_ghost.value),
            )
        self.show_replay()

    def _step_replay(self, d: int) -> None:
        v = int(self.replay_slider.value) + d
        self.replay_slider.value = min(max(v, 0), int(self.replay_slider.max))

    def show_replay(self) -> str:
        from workflow.review import ReviewError, replay_frame

        ep = getattr(self, "replay_episode", None)
        if ep is None:
            return ""
        try:
            f = replay_frame(self.lv.engine, ep, int(self.replay_slider.value))
        except ReviewError as e:
            self.replay_md.content = f"**{md_text(e)}**"
            return self.replay_md.content
        srv = self.server
        with srv.atomic():
            if f.views is not None:
                for h, img in zip(self.replay_views, f.views, strict=True):
                    h.image = img
            who = f.intervention + (" · relabelled" if f.relabelled else "")
            p_to = f"{f.p_to:.2f}" if f.p_to is not None else "-"
            human = "-" if f.a_human is None else "/".join(f"{v:.2f}" for v in f.a_human)
            self.replay_md.content = (
                f"episode **{ep}** frame **{f.index}** / {f.frames - 1} · t {f.time:.1f} s · "
                f"**{f.speed * 3.6:.0f} km/h** · {f.instruction}  \n"
                f"intervention **{who}** · T {f.t_value:.2f} · P_to {p_to} · "
                f"a_exec {'/'.join(f'{v:.2f}' for v in f.a_exec)} · a_human {human}"
                + ("" if f.views is not None else "  \n(recorded without camera views)")
                + f"  \n[download episode {ep} as a video (MP4: views, bird's-eye view, HUD)]"
                f"(/api/episodes/{int(ep)}/video.mp4)"
            )
            if self.scene is not None:
                self.scene.show_ghost(f.x, f.y, f.heading, self.replay_ghost.value)
        return self.replay_md.content

    def relabel_span(self) -> str:
        from workflow.review import ReviewError, relabel

        ep = getattr(self, "replay_episode", None)
        if ep is None:
            self.rl_feedback.content = "pick an episode first"
            return self.rl_feedback.content
        action = ((float(self.rl_steer.value), float(self.rl_throttle.value),
                   float(self.rl_brake.value)) if self.rl_use_action.value else None)  # fmt: skip
        try:
            out = relabel(self.lv.engine, ep, int(self.rl_start.value), int(self.rl_end.value),
                          self.rl_reviewer.value, action, self.rl_command.value.strip() or None)  # fmt: skip
        except (ReviewError, ValueError) as e:  # UnknownCommand is a ValueError
            self.rl_feedback.content = f"refused: {md_text(e)}"
            return self.rl_feedback.content
        self.rl_feedback.content = (
            f"relabel {out['id']}: frames {out['start']}..{out['end'] - 1} of episode {ep}; "
            f"{out['frames']} enter D_IA as `relabel` (by {md_text(out['reviewer'])})"
        )
        return self.rl_feedback.content

    def _replay_tab(self, srv) -> None:
        gui = srv.gui
        blank = np.zeros((144, 256, 3), np.uint8)
        self.replay_pick = gui.add_dropdown("Episode", ("(none yet)",))
        self.replay_slider = gui.add_slider("Frame", 0, 1, 1, 0)
        with gui.add_folder("Step", expand_by_default=False):
            gui.add_button("Previous frame").on_click(lambda _: self._step_replay(-1))
            gui.add_button("Next frame").on_click(lambda _: self._step_replay(1))
        self.replay_views = [gui.add_image(blank, label=f"replay {v}", format="jpeg")
                             for v in VIEWS]  # fmt: skip
        self.replay_md = gui.add_markdown("pick an episode")
        # The replayed car and its trail stay out of the live scene unless asked for here.
        self.replay_ghost = gui.add_checkbox("Show the replayed car in the 3D scene", False)
        self.replay_ghost.on_update(lambda _: self._ghost_shown())
        self.replay_pick.on_update(lambda _: self.open_replay())
        self.replay_slider.on_update(lambda _: self.show_replay())
        with gui.add_folder("Relabel: should have intervened"):
            self.rl_start = gui.add_number("Span start", 0, min=0, step=1)
            self.rl_end = gui.add_number("Span end (excl.)", 1, min=1, step=1)
            gui.add_button("Span starts here").on_click(
                lambda _: setattr(self.rl_start, "value", int(self.replay_slider.value))
            )
            gui.add_button("Span ends here").on_click(
                lambda _: setattr(self.rl_end, "value", int(self.replay_slider.value) + 1)
            )
            name = getattr(getattr(self.lv, "settings", None), "supervisor_name", "reviewer")
            self.rl_reviewer = gui.add_text("Reviewer", name)
            self.rl_command = gui.add_text("Command (optional)", "", hint="e.g. slow down")
            self.rl_use_action = gui.add_checkbox("Give an action", True)
            self.rl_steer = gui.add_slider("Steer", -1.0, 1.0, 0.05, 0.0)
            self.rl_throttle = gui.add_slider("Throttle", 0.0, 1.0, 0.05, 0.0)
            self.rl_brake = gui.add_slider("Brake", 0.0, 1.0, 0.05, 0.5)
            gui.add_button("Relabel the span").on_click(lambda _: self.relabel_span())
            self.rl_feedback = gui.add_markdown("")

    def _ghost_shown(self) -> None:
        """The Replay tab's checkbox: the replayed car and its trail in the 3D scene or not."""
        on = bool(self.replay_ghost.value)
        if self.scene is not None:
            self.scene.ghost_visible(on)
        if getattr(self, "_replay_trail", None) is not None:
            self._replay_trail.visible = on
