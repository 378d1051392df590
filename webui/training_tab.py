"""The dashboard's Training tab: the intervention buffer against capacity, start a round, the
current round's phase, progress, clock and loss, the newest evaluations, the round history
charts, the model list with activate and roll back, and the episode list. A part of
:class:`webui.panel.Panel`."""

from __future__ import annotations

import contextlib

import numpy as np

from webui.markup import md_text


def _mmss(seconds: float) -> str:
    m, sec = divmod(int(round(seconds)), 60)
    return f"{m // 60}:{m % 60:02d}:{sec:02d}" if m >= 60 else f"{m}:{sec:02d}"


def _queued(job: dict) -> str:
    """A queued round's or evaluation's place in the queue and what it waits for."""
    why = f" · waiting: {job['waiting_for']}" if job.get("waiting_for") else ""
    return f" · position {job['queue_position']} in the queue{why}"


def round_clock(r: dict) -> str:
    """A round's place in the queue, or its elapsed time, ETA and validation routes, as the
    Training tab shows them (``workflow.round_queue.round_out``'s fields)."""
    if r.get("queue_position"):
        return _queued(r)
    pr = r.get("progress") or {}
    bits = []
    if r.get("elapsed_s") is not None:
        bits.append(f"elapsed {_mmss(r['elapsed_s'])}")
    if r.get("eta_s") is not None:
        bits.append(f"ETA {_mmss(r['eta_s'])}")
    elif r.get("eta_training_s") is not None:  # a first round: validation has no pace yet
        bits.append(f"training ETA {_mmss(r['eta_training_s'])}, then validation")
    if r.get("phase") == "validating" and pr.get("routes_total"):
        bits.append(f"validation route {pr.get('routes_done', 0)}/{pr['routes_total']}"
                    + (f" ({pr['route']})" if pr.get("route") else ""))  # fmt: skip
    return "".join(f" · {b}" for b in bits)


def evaluation_line(ev: dict) -> str:
    """An evaluation as the Training tab lists it (``workflow.evaluations.eval_out``'s fields):
    who drives what, its place in the queue or its routes so far, and its DS per group once
    finished. The suite and the model are the requester's text, so they are escaped."""
    model = f" + {md_text(ev['model'])}" if ev.get("model") else ""
    head = f"evaluation **{ev['id']}** {ev['status']} · {md_text(ev['agent'])}{model} on {md_text(ev['suite'])}"
    if ev.get("queue_position"):
        return head + _queued(ev)
    if ev["status"] == "running" and ev.get("routes_total"):
        return f"{head} · route {ev['routes_done']}/{ev['routes_total']} done"
    groups = ev.get("groups") or {}
    ds = " · ".join(f"{g} DS {v['ds']:.1f}" for g, v in groups.items() if isinstance(v, dict)
                    and isinstance(v.get("ds"), (int, float)))  # fmt: skip
    err = f" · {md_text(ev['error'])}" if ev.get("error") else ""
    return head + (f" · {ds}" if ds else "") + err


class TrainingTab:
    """The Training tab's widgets, callbacks and refresh (mixed into :class:`webui.panel.Panel`,
    whose state it shares)."""

    def start_round(self) -> str:
        from workflow.round_queue import RoundBusy

        try:
            self.message = f"round {self.lv.request_round('request')} queued"
        except RoundBusy as e:
            self.message = f"refused: {e}"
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

    def activate_picked(self) -> str:
        from storage import registry

        vid = self._model_ids.get(self.model_pick.value)
        if vid is None:
            self.message = "pick a model first"
            return self.message
        force = self._confirm_rejected == vid
        self._confirm_rejected = None
        try:
            self.lv.activate(vid, force=force)
            self.message = f"activated v{vid}: it serves once loaded and tested"
        except registry.RejectedModel:
            # Ask once: the same button again serves it anyway.
            self._confirm_rejected = vid
            self.message = (f"v{vid} was rejected (refused by validation or rolled back from): "
                            "press Activate again to serve it anyway")  # fmt: skip
        except registry.RegistryError as e:
            self.message = f"refused: {str(e).strip(chr(39))}"
        return self.message

    def _training_tab(self, srv) -> None:
        import viser.uplot

        gui = srv.gui
        self.buffer = gui.add_progress_bar(0.0)
        self.training = gui.add_markdown("")
        gui.add_button("Start training round").on_click(lambda _: self.start_round())
        # No rounds yet: one empty round 1 (zeros drew a red point at the origin).
        z = np.full(1, np.nan)
        self.history = gui.add_uplot(
            (np.ones(1), z, z, z),
            (viser.uplot.Series(label="round"),
             viser.uplot.Series(label="val DS", stroke="green"),
             viser.uplot.Series(label="val DA [%]", stroke="blue"),
             viser.uplot.Series(label="intervention rate [%]", stroke="red")),
            title="rounds", aspect=1.5,
            # Round numbers, not timestamps; every series is 0-100, with room for the top tick.
            scales={"x": viser.uplot.Scale(time=False),
                    "y": viser.uplot.Scale(auto=False, range=(0.0, 105.0))},
            axes=(viser.uplot.Axis(label="round", incrs=(1.0, 2.0, 5.0, 10.0, 20.0, 50.0)),
                  viser.uplot.Axis(label="%", size=44.0)),  # the legend names the series
        )  # fmt: skip
        self.model_pick = gui.add_dropdown("Model", ("(none yet)",))
        gui.add_button("Activate the selected model").on_click(lambda _: self.activate_picked())
        gui.add_button("Roll back the model").on_click(lambda _: self.rollback())
        self.models_md = gui.add_markdown("")
        self.episodes_md = gui.add_markdown("")

    def _show_training(self) -> None:
        from storage import registry
        from workflow.evaluations import list_evaluations
        from workflow.review import recent_episodes
        from workflow.round_queue import round_history

        lv = self.lv
        cap = lv.trigger.cfg.capacity
        try:
            n = lv.new_intervention_frames()
            rounds = lv.recent_rounds(3)
            hist = round_history(lv.engine)
            models = registry.list_versions(lv.engine)
            eps = recent_episodes(lv.engine, 20)
        except Exception:  # noqa: BLE001  (a busy database: next time)
            return
        self.buffer.value = min(100.0, 100.0 * n / max(cap, 1))
        lines = [f"intervention frames since the last round: **{n}** / {cap}"]
        for r in rounds:
            pr = r["progress"]
            loss = f" · loss {pr['loss']:.3f}" if isinstance(pr.get("loss"), float) else ""
            ep = f" · epoch {pr.get('epoch')}/{pr.get('epochs')}" if pr.get("epochs") else ""
            sm = r.get("summary") or {}
            out = (f" · val DS {sm['val_ds']:.1f} vs {sm['val_ds_opt']:.1f}: "
                   f"{'promoted' if sm.get('promoted') else 'not promoted'}"
                   if sm.get("val_ds") is not None else "")  # fmt: skip
            lines.append(f"round **{r['id']}** {r['status']} ({r['trigger']})"
                         f"{' · ' + r['phase'] if r.get('phase') else ''}{ep}{loss}"
                         f"{round_clock(r)}{out}")  # fmt: skip
        served = lv.loop.served_version()
        with contextlib.suppress(Exception):  # a busy database: next time
            lines += [evaluation_line(ev) for ev in list_evaluations(lv.engine, 3)]
        lines.append(f"serving {'v' + str(served) if served else 'no registered model'}")
        if served:
            with contextlib.suppress(Exception):  # a busy database: next time
                chain = registry.lineage(lv.engine, served)
                lines.append("lineage: " + " ← ".join(
                    f"v{m.id} ({m.role})" for m in chain))  # fmt: skip
        self.training.content = "  \n".join(lines)
        if hist:

            def col(k: str, scale: float = 1.0) -> np.ndarray:
                return np.array([np.nan if h[k] is None else h[k] * scale for h in hist])

            self.history.data = (np.array([h["id"] for h in hist], np.float64), col("val_ds"),
                                 col("val_da"), col("intervention_rate", 100.0))  # fmt: skip
        labels = {}
        for m in reversed(models):
            da = m.metrics.get("best_val_da") if isinstance(m.metrics, dict) else None
            label = f"v{m.id} · {m.status} · {m.role}" + (
                f" · val DA {da:.0f} %" if isinstance(da, float) else "")  # fmt: skip
            labels[label] = m.id
        if labels and labels != self._model_ids:
            keep = self.model_pick.value
            self._model_ids = labels
            self.model_pick.options = tuple(labels)
            if keep in labels:
                self.model_pick.value = keep
        self.models_md.content = "models: " + ", ".join(
            f"**v{m.id}** {m.status}" for m in reversed(models[-8:])
        )
        rows = [
            "| episode | station | route | status | DS | RC | IS |",
            "|---|---|---|---|---|---|---|",
        ]
        for e in eps[:8]:
            f = [
                ("-" if e[k] is None else f"{e[k]:.{d}f}")
                for k, d in (("ds", 1), ("rc", 1), ("is", 2))
            ]
            st = md_text(e["station"] or "headless")
            rows.append(f"| {e['id']} | {st} | {e['route']} | {e['status']} | {' | '.join(f)} |")
        self.episodes_md.content = "\n".join(rows)
        ep_labels = {f"#{e['id']} {e['route']} · {e['status']}"
                     + (f" · DS {e['ds']:.0f}" if e["ds"] is not None else ""): e["id"]
                     for e in eps}  # fmt: skip
        if ep_labels and set(ep_labels.values()) != set(self._episode_ids.values()):
            keep = self.replay_pick.value
            self._episode_ids = ep_labels
            self.replay_pick.options = tuple(ep_labels)
            if keep in ep_labels:
                self.replay_pick.value = keep
            else:  # the newest recorded episode, not the one still being recorded
                done = [
                    lb for lb, e in zip(ep_labels, eps, strict=True) if e["status"] != "running"
                ]
                if done:
                    self.replay_pick.value = done[0]
