"""The live server's parts, composed: database, recorder, supervision loop, model watcher
(hot swap), round triggers, trainer worker and the dashboard. :func:`server.app.create_app`'s
lifespan calls :meth:`LiveServer.start` and :meth:`LiveServer.stop`; the REST routes call its
services (they only *request*: the loop thread consumes)."""

from __future__ import annotations

import contextlib
import gc
import os
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import func, select

from server.hotswap import LoadedModel, ModelMailbox, ModelWatcher, SwapRefused, load_verified
from server.live_recorder import LiveRecorder
from server.loop import LoopConfig, SupervisionLoop
from server.settings import Settings
from sim.hil.gate import RobotGate
from storage import registry
from storage.lifecycle import check_integrity, lease_s, recover
from storage.models import Frame, TrainingRound
from storage.schema import open_database
from workflow.control import ControlEvents, Wheel
from workflow.round_queue import RoundTrigger, TriggerConfig, queue_round
from workflow.rounds import LIVE_SUPERVISOR
from workflow.scales import SCALES


class StartupError(RuntimeError):
    """The server cannot start (a bad database URL, a model that fails its checks, ...)."""


@dataclass(frozen=True)
class ModelChoice:
    """What ``settings.model`` / ``PUT /api/session`` named, resolved."""

    follow: bool
    """Follow the registry's active model (promotions and roll backs swap in)."""
    model: LoadedModel | None


class LiveServer:
    """See the module docstring."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.started = time.time()
        try:
            # The recovery pass here, not inside open_database: /health reports what it did.
            self.engine = open_database(settings.db_url, recover_stale=False)
            check_integrity(self.engine)
        except Exception as e:  # noqa: BLE001
            raise StartupError(str(e)) from None
        self.recovered = recover(self.engine)
        self.controls = ControlEvents()
        self.wheel = Wheel()
        self.mailbox = ModelMailbox()
        self.recorder = LiveRecorder(self.engine, settings.jpeg_quality, station=settings.station)
        try:
            lcfg = LoopConfig(
                routes=tuple(settings.routes), agent=settings.agent, rate_hz=settings.rate_hz,
                seed=settings.seed, threshold=settings.threshold, deadman_s=settings.deadman_s,
                supervisor=f"{LIVE_SUPERVISOR}:{settings.supervisor_name}",
                max_steps=settings.episode_frames,
                gate=RobotGate(settings.gate_p_to, settings.gate_uncertainty)
                if settings.gate_p_to is not None or settings.gate_uncertainty is not None
                else None,
            )  # fmt: skip
        except ValueError as e:
            raise StartupError(str(e)) from None
        sc = SCALES[settings.round_scale]
        self.trigger = RoundTrigger(TriggerConfig(capacity=settings.capacity or sc.capacity))
        self._iv_lock = threading.Lock()
        self.loop = SupervisionLoop(
            lcfg, self.recorder, self.controls, self.mailbox, on_episode=self._on_episode
        )
        self.watcher = ModelWatcher(
            self.engine, self.mailbox, self.loop.probe, self.loop.served_version
        )
        choice = self.resolve_model(settings.model)
        self.loop.model = choice.model
        self.watcher.follow = choice.follow
        self.worker = None
        if settings.trainer_mode == "inprocess":
            from trainer.worker import TrainerWorker
            from workflow.jobs import JOBS

            self.worker = TrainerWorker(
                settings.db_url, self.engine, JOBS, threads=settings.trainer_threads
            )
        self.ui = None
        self._tick_stop = threading.Event()
        self._trigger_thread = threading.Thread(
            target=self._trigger_loop, name="round-trigger", daemon=True
        )
        self._frame_mark = self._max_frame_id()
        self.last_auto_round: int | None = None
        self._retention_thread = threading.Thread(
            target=self._retention_loop, name="retention", daemon=True
        )
        self.retention: dict | None = None
        from workflow.videos import VideoJobs

        self.videos = VideoJobs(Path(tempfile.gettempdir()) / f"hilobc-videos-{os.getpid()}")
        """Episode videos for the API and the dashboard (``workflow.videos``)."""
        """The last retention pass (``storage.retention``), for ``/health``."""

    # -- models -------------------------------------------------------------------------------

    def resolve_model(self, spec: str | None) -> ModelChoice:
        """A model spec as a loaded, tested model (off the loop thread). Raises
        :class:`StartupError` / ``KeyError`` with the reason."""
        from trainer.agent import resolve_model

        if spec is None:
            return ModelChoice(False, None)
        if spec == "active":
            rec = registry.active(self.engine)
            if rec is None:
                # A fresh database drives base + the shipped pi_0 from the start (make run).
                from workflow.models import register_model

                register_model(self.engine, "pi0")
                rec = registry.active(self.engine)
            assert rec is not None
            try:
                return ModelChoice(True, self.watcher.load(rec))
            except SwapRefused as e:
                raise StartupError(f"the active model v{rec.id} cannot serve: {e}") from None
        ref = resolve_model(spec, self.settings.db_url)
        try:
            # A version is labelled as the active one is ('v3'), a file or shipped name as given.
            label = f"v{ref.version}" if ref.version is not None else spec
            return ModelChoice(False, load_verified(ref, self.loop.probe(), label=label))
        except SwapRefused as e:
            raise StartupError(str(e)) from None

    # -- supervision requests (REST, WebSocket and the dashboard share these) ----------------

    def control(self, event: str, detail: str | None = None) -> str:
        """Request a phase change; :class:`workflow.control.IllegalTransition` (naming what is
        allowed now) when the current phase does not allow it. Returns the current mode."""
        from workflow.control import Phase, transition

        phase = Phase(self.loop.latest.get().mode)
        transition(phase, event)  # raises IllegalTransition
        self.controls.request(event, detail)
        return phase.value

    def prompt(self, text: str) -> str:
        """Parse a prompt (:class:`workflow.control.UnknownCommand` lists what is understood)
        and request it; the controller command."""
        from workflow.control import parse_prompt

        cmd = parse_prompt(text)
        self.control("prompt", text)
        return cmd

    def activate(self, version_id: int, force: bool = False) -> int:
        """Make a registered version the active one and follow the registry (it serves once
        loaded and tested); ``registry.RegistryError`` for an unknown version,
        ``registry.RejectedModel`` for a rejected one without ``force``."""
        rec = registry.promote(self.engine, version_id, reason="activate", force=force)
        self._follow_registry()
        return rec.id

    def rollback(self) -> int:
        """Roll the registry back and follow it again (the previous model is still loaded, so
        it serves on the next tick); ``registry.RegistryError`` when there is nothing to roll
        back to. The new active version."""
        rec = registry.rollback(self.engine)
        self._follow_registry()
        return rec.id

    def _follow_registry(self) -> None:
        """Serve the registry's active model again (a pinned choice's in-flight offer is void)."""
        if not self.watcher.follow:
            self.mailbox.pin()
        self.watcher.follow = True
        self.watcher.poke()

    # -- rounds ---------------------------------------------------------------------------------

    def _max_frame_id(self) -> int:
        with self.engine.connect() as c:
            return int(c.execute(select(func.max(Frame.id))).scalar_one() or 0)

    def _on_episode(self, result: dict) -> None:
        # The loop thread: cheap, no database.
        self.trigger.observe(
            result["ds"], result["interventions"]["frames"], max(result["steps"], 1)
        )

    def live_spec(self) -> dict:
        s = self.settings
        return {"agent": self.loop.agent, "scale": s.round_scale, "margin": s.margin,
                "mode": s.round_mode, "models_dir": s.models_dir,
                "se_factor": s.round_se_factor, "is_tolerance": s.round_is_tolerance,
                "train_options": s.round_train_options(),
                "fusion": s.round_fusion_json(),
                "validation_workers": s.round_validation_workers}  # fmt: skip

    def open_rounds(self) -> int:
        with self.engine.connect() as c:
            return int(c.execute(
                select(func.count()).select_from(TrainingRound)
                .where(TrainingRound.status.in_(("queued", "running")))
            ).scalar_one())  # fmt: skip

    def recent_rounds(self, n: int = 3) -> list[dict]:
        """The latest ``n`` rounds (newest first), as the API shows them."""
        from storage.engine import read_session
        from workflow.round_queue import round_out

        with read_session(self.engine) as s:
            q = select(TrainingRound).order_by(TrainingRound.id.desc()).limit(n)
            return [round_out(r) for r in s.scalars(q)]

    def request_round(self, trigger: str = "request", note: str | None = None) -> int:
        return queue_round(self.engine, trigger, self.live_spec(), note=note)

    def new_intervention_frames(self) -> int:
        """Corrections since the trigger's mark (deadman-braked frames are not corrections)."""
        from storage.datasets import corrections_since

        return corrections_since(self.engine, self._frame_mark)

    def _last_round_status(self) -> str | None:
        with self.engine.connect() as c:
            return c.execute(select(TrainingRound.status).order_by(TrainingRound.id.desc())
                             .limit(1)).scalar_one_or_none()  # fmt: skip

    def _trigger_loop(self) -> None:
        """Capacity and bottleneck triggers, off the loop thread: one look every 2 s."""
        busy = False
        last_recover = time.monotonic()
        while not self._tick_stop.wait(2.0):
            if time.monotonic() - last_recover > lease_s() / 2:
                # A trainer on another host (external mode) that died leaves its round
                # running: its lease runs out and it is failed here (storage.lifecycle).
                with contextlib.suppress(Exception):
                    recover(self.engine)
                last_recover = time.monotonic()
            self._prevalidate()
            if not self.settings.auto_rounds:
                continue
            try:
                if self.open_rounds():
                    busy = True
                    continue
                if busy:
                    # A round just ended: the next window is the new reference (as after a
                    # promotion in `hilobc rounds`), so one bad stretch fires one round.
                    self.trigger.rebase()
                    busy = False
                    if self._last_round_status() == "cancelled":
                        # The user said no to a round on these frames: they do not fire the
                        # next one either (issue "cockpit" 7).
                        self._frame_mark = self._max_frame_id()
                fired = self.trigger.fired(self.new_intervention_frames())
                if fired in ("capacity", "bottleneck"):
                    self.last_auto_round = self.request_round(fired)
                    self._frame_mark = self._max_frame_id()
            except Exception:  # noqa: BLE001  (a busy database: look again next time)
                continue

    def _prevalidate(self) -> None:
        """Have the trainer measure the served model's validation while no round is open
        (``workflow.evaluations.queue_prevalidation``: once per model and settings)."""
        st = self.settings
        if not st.round_prevalidate or st.trainer_mode == "off":
            return
        with contextlib.suppress(Exception):  # a busy database: look again next time
            if not self.open_rounds():
                from workflow.evaluations import queue_prevalidation

                queue_prevalidation(self.engine, self.live_spec())

    def _retention_loop(self) -> None:
        """Clear the views no training set needs, every ``retention_interval_s`` (its own
        thread: it only writes the database, in short batches; the loop never waits on it)."""
        from storage.retention import prune_views

        st = self.settings
        while not self._tick_stop.wait(st.retention_interval_s):
            try:
                r = prune_views(self.engine, st.retention_hours)
                self.retention = {"at": time.time(), "episodes": r.episodes, "frames": r.frames,
                                  "bytes": r.bytes, "skipped": r.skipped, "error": None}  # fmt: skip
            except Exception as e:  # noqa: BLE001  (a busy database: try again next time)
                self.retention = {"at": time.time(), "error": f"{type(e).__name__}: {e}"[:300]}

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        # Everything built so far (torch, the model, the road network) lives as long as the
        # server: keep it out of the cyclic collector's full passes, which otherwise walk it
        # all and can stall the loop thread for tens of milliseconds.
        gc.freeze()
        self.recorder.start()
        self.loop.start()
        self.watcher.start()
        self._trigger_thread.start()
        if self.settings.retention_hours is not None:
            self._retention_thread.start()
        if self.worker is not None:
            self.worker.start()
        if self.settings.ui:
            from webui.panel import Panel

            self.ui = Panel(self, port=self.settings.viser_port)
            self.ui.start()

    def stop(self) -> None:
        """Stop everything that started (also after a failed start), the loop before the
        recorder so the last frames and the episode's close reach the database."""
        self._tick_stop.set()
        parts = [self.ui, self.loop, self.recorder, self.watcher, self.worker]
        for part in parts:
            if part is None:
                continue
            with contextlib.suppress(RuntimeError):  # a thread that never started
                part.stop()
        self.engine.dispose()

    def health(self) -> dict:
        lp = self.loop
        problems = []
        if not lp.alive:
            problems.append("the supervision loop is not running")
        if lp.build_error:
            problems.append(f"session: {lp.build_error}")
        if self.recorder.errors:
            problems.append(f"recorder: {self.recorder.last_error}")
        if self.worker is not None and not self.worker.alive:
            problems.append("the trainer worker is not running")
        warnings = []
        share = lp.stats.overrun_share()
        if lp.stats.overloaded:
            warnings.append(f"overloaded: {100 * share:.0f} % of the last minute's ticks overran "
                            f"their {1e3 / self.settings.rate_hz:.0f} ms period (the machine is "
                            "busy: a trainer at one thread, a browser, an export?)")  # fmt: skip
        m = lp.model
        if self.settings.gate_uncertainty is not None and (
            m is None or getattr(m.policy.model, "posterior_std", None) is None
        ):
            # Not a fault of the loop, but the gate the operator set cannot fire: say so.
            warnings.append("robot gate: the served model has no posterior, so its uncertainty "
                            "asks for nothing (serve a --mode bayes model)")  # fmt: skip
        return {
            "status": "ok" if not problems else "degraded",
            "problems": problems,
            "warnings": warnings,
            "uptime_s": round(time.time() - self.started, 1),
            "recovered": self.recovered,
            "retention": None if self.settings.retention_hours is None else {
                "keep_hours": self.settings.retention_hours, "last": self.retention},
            "trainer": {"mode": self.settings.trainer_mode,
                        "alive": self.worker.alive if self.worker else None,
                        "pid": self.worker.pid if self.worker else None,
                        "restarts": self.worker.restarts if self.worker else 0},
            "model_watcher": {"follow": self.watcher.follow, "refused": self.watcher.refused,
                              "last_error": self.watcher.last_error},
        }  # fmt: skip
