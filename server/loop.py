"""The live supervision loop: one thread steps the world at a fixed rate on the monotonic clock.

Each tick: take a swapped-in model from the mailbox -> apply session commands (pause, resume,
reset, route / agent / model changes) -> consume the pending control requests and move the
supervision phase (:mod:`workflow.control`) -> one :meth:`sim.hil.episode.EpisodeSession.step`
(observe, base action, MOBC's action and P_to, T, arbitration: the supervisor over eq. 4, world
step, score) -> hand the frame to the recorder (a queue) -> publish the latest
:class:`Snapshot` (latest wins; the dashboard and the API read it from their own threads).

Nothing on the tick waits on the database, the network, the browser or training: recording is
a queue (:mod:`server.live_recorder`), models arrive loaded and tested
(:mod:`server.hotswap`), and a new episode's world, whose first camera frame costs 100-500 ms
to set up, is built and warmed up by a builder thread while the loop keeps ticking. A tick that
ends past its slot is an **overrun**; the schedule then restarts from now instead of bursting
to catch up (a real-time loop never runs the world faster than real time).

Session states: ``running``; ``paused`` (the world holds still); ``loading`` (the next
episode is being built: after a route ends, a reset, or a route / agent change). When a route
ends the session moves on to the next route of the playlist.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from server.hotswap import LoadedModel, ModelMailbox
from server.live_recorder import Abort, Begin, EventMsg, Finish, FrameMsg
from sim.agents.base import make_agent
from sim.agents.controller import CommandController
from sim.hil.episode import EpisodeSession, FrameRecord
from sim.hil.gate import RobotGate
from sim.world.core import Observation, observe
from workflow.control import (
    DEADMAN_S,
    ControlEvents,
    HumanInput,
    IllegalTransition,
    LiveSupervisor,
    Phase,
    Transition,
    parse_prompt,
    transition,
)
from workflow.records import reason
from workflow.snapshot import Snapshot


@dataclass(frozen=True)
class LoopConfig:
    """What the loop drives. Validated on construction."""

    routes: tuple[str, ...]
    """The playlist: route ids, driven in order and then again."""
    agent: str = "weak"
    """The base agent."""
    rate_hz: float = 15.0
    seed: int = 0
    threshold: float = 0.6
    """Takeover alert threshold on T."""
    deadman_s: float = DEADMAN_S
    supervisor: str = "human"
    """Stored on the episodes (``human:<name>``)."""
    max_steps: int | None = None
    """End each episode after this many frames (short episodes for tests and demos)."""
    gate: RobotGate | None = None
    """Lets MOBC's P_to / uncertainty raise the takeover alert (``sim.hil.gate``)."""

    def __post_init__(self) -> None:
        from sim.agents.base import base_policies
        from sim.road.routes import get_route

        if not self.routes:
            raise ValueError("the playlist needs at least one route")
        for r in self.routes:
            try:
                get_route(r)
            except KeyError as e:
                raise ValueError(reason(e)) from None
        if self.agent not in base_policies():
            raise ValueError(f"the live base agent must be one of {', '.join(base_policies())}; "
                             f"got {self.agent!r}")  # fmt: skip
        if not 1.0 <= self.rate_hz <= 60.0:
            raise ValueError("the loop rate must be in 1..60 Hz")
        if not self.threshold > 0.0:
            raise ValueError("the takeover threshold must be > 0")
        if not 0.05 <= self.deadman_s <= 10.0:
            raise ValueError("the deadman timeout must be in 0.05..10 s")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError("max_steps must be >= 1")


class LatestSlot:
    """The latest :class:`Snapshot`; readers can wait for a newer one."""

    def __init__(self, first: Snapshot) -> None:
        self._cond = threading.Condition()
        self._snap = first

    def set(self, snap: Snapshot) -> None:
        with self._cond:
            self._snap = snap
            self._cond.notify_all()

    def get(self) -> Snapshot:
        with self._cond:
            return self._snap

    def wait_newer(self, tick: int, timeout: float) -> Snapshot:
        with self._cond:
            self._cond.wait_for(lambda: self._snap.tick > tick, timeout)
            return self._snap


class SessionCommands:
    """Locked request/consume queue of session commands (pause, resume, reset, configure)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._q: deque[tuple[str, dict]] = deque(maxlen=32)

    def request(self, cmd: str, **kw: object) -> None:
        if cmd not in ("pause", "resume", "reset", "configure", "model"):
            raise ValueError(f"unknown session command {cmd!r}")
        with self._lock:
            self._q.append((cmd, kw))

    def consume(self) -> list[tuple[str, dict]]:
        with self._lock:
            out = list(self._q)
            self._q.clear()
            return out


OVERLOAD_SHARE = 0.05
"""Above this share of overrun ticks over the last minute the loop counts as overloaded:
/health warns and the HUD turns amber (issue "cockpit" 8)."""
OVERLOAD_WINDOW_S = 60.0


@dataclass
class LoopStats:
    """Counters read by /metrics and the benchmark (written by the loop thread only)."""

    ticks: int = 0
    steps: int = 0
    overruns: int = 0
    intervention_frames: int = 0
    interventions: int = 0
    deadman_stops: int = 0
    illegal_requests: int = 0
    swaps: int = 0
    episodes_finished: int = 0
    tick_s: deque = field(default_factory=lambda: deque(maxlen=20000))
    """Durations of the recent ticks [s]."""
    rate_hz: float = 0.0
    """Achieved tick rate over the last second."""
    slow: deque = field(default_factory=lambda: deque(maxlen=50))
    """The recent overruns: {tick, frame, ms, state, mode} (to find what made them slow)."""
    recent: deque = field(default_factory=lambda: deque(maxlen=60 * 60))
    """(monotonic time [s], overran) of the ticks of about the last minute (60 Hz at most)."""

    def overrun_share(self, window_s: float = OVERLOAD_WINDOW_S) -> float:
        """The share of ticks that overran their period over the last ``window_s``."""
        if not self.recent:
            return 0.0
        t_end = self.recent[-1][0]
        sel = [o for t, o in list(self.recent) if t >= t_end - window_s]
        return sum(sel) / len(sel) if sel else 0.0

    @property
    def overloaded(self) -> bool:
        """More than :data:`OVERLOAD_SHARE` of the last minute's ticks overran."""
        return self.overrun_share() > OVERLOAD_SHARE

    def percentiles(self, last: int | None = None) -> dict:
        """p50 / p99 / max tick duration [ms] over the recent ticks (the ``last`` ones)."""
        a = np.asarray(self.tick_s, dtype=np.float64)
        if last is not None:
            a = a[-last:]
        if a.size == 0:
            return {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
        return {
            "p50_ms": round(float(np.percentile(a, 50)) * 1e3, 2),
            "p99_ms": round(float(np.percentile(a, 99)) * 1e3, 2),
            "max_ms": round(float(a.max()) * 1e3, 2),
            "n": int(a.size),
        }


class SupervisionLoop:
    """The loop thread (see the module docstring)."""

    def __init__(
        self,
        cfg: LoopConfig,
        recorder,  # (server.live_recorder.LiveRecorder, or anything with put())
        controls: ControlEvents | None = None,
        mailbox: ModelMailbox | None = None,
        model: LoadedModel | None = None,
        on_episode: Callable[[dict], None] | None = None,
        on_tick: Callable[[Snapshot, float], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.recorder = recorder
        self.controls = controls or ControlEvents()
        self.commands = SessionCommands()
        self.mailbox = mailbox or ModelMailbox()
        self.model = model
        self.on_episode = on_episode
        """Called on the loop thread with each ended episode's result JSON (keep it cheap)."""
        self.on_tick = on_tick
        """Called on the loop thread with the snapshot and the tick duration (metrics)."""
        self.stats = LoopStats()
        self.sup = LiveSupervisor(cfg.threshold)
        self.agent = cfg.agent
        self.playlist = list(cfg.routes)
        self._route_i = 0
        self._episode = -1
        self.session: EpisodeSession | None = None
        self.paused = False
        self._deadman_since: float | None = None
        self._phase_reason: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="supervision-loop", daemon=True)
        self._builder: threading.Thread | None = None
        self._built: tuple | None = None
        self._build_gen = 0
        self._built_lock = threading.Lock()
        self.build_error: str | None = None
        self.tick_error: str | None = None
        """The last exception a tick raised (the episode was aborted; /health shows it)."""
        self._tick_errors = 0
        self.latest = LatestSlot(self._blank("loading"))
        self._last_obs: Observation | None = None
        self._lights: list[tuple[tuple[str, str], float, float]] = []
        self._t_rate = (time.monotonic(), 0)

    # -- public, any thread ---------------------------------------------------------------

    @property
    def period(self) -> float:
        return 1.0 / self.cfg.rate_hz

    def start(self) -> None:
        self._request_build()
        self._thread.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop ticking, then close the open episode as aborted (its frames are kept)."""
        self._stop.set()
        self._thread.join(timeout)
        if self.session is not None and not self._thread.is_alive():
            self._close_episode(aborted="server stopped")

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def probe(self) -> Observation:
        """An observation with cameras for a model's test inference (the latest one, or one
        of a fresh world on the first route)."""
        if self._last_obs is not None and self._last_obs.cameras is not None:
            return self._last_obs
        from sim.world.core import World

        w = World(self.playlist[0], seed=self.cfg.seed)
        return observe(w, cameras=True)

    def served_version(self) -> int | None:
        m = self.model
        return m.version if m is not None else None

    # -- episodes ---------------------------------------------------------------------------

    def _blank(self, state: str) -> Snapshot:
        return Snapshot(
            tick=self.stats.ticks, state=state, episode=max(self._episode, 0),
            route=self.playlist[self._route_i], agent=self.agent, mode=self.sup.phase.value,
            model_version=self.served_version(), model=self.model.label if self.model else None,
            wall=time.monotonic(),
        )  # fmt: skip

    def _request_build(self) -> None:
        """Build the next episode's session on a helper thread (the first camera frame of a
        world sets up its renderer: far longer than a tick)."""
        route, agent, seed = self.playlist[self._route_i], self.agent, self.cfg.seed
        with self._built_lock:
            self._build_gen += 1
            gen, self._built = self._build_gen, None  # an older build is never driven

        def build() -> None:
            try:
                s = EpisodeSession(route, make_agent(agent, seed=seed), supervisor=None,
                                   seed=seed, cameras=True, max_steps=self.cfg.max_steps)  # fmt: skip
                observe(s.world, cameras=True)  # warm the renderer up, off the loop thread
                ctrl = CommandController(s.route)  # indexes every lane: not on the tick
                lights = _light_posts(s.world)
                with self._built_lock:
                    if gen == self._build_gen:
                        self._built = (s, ctrl, agent, lights)
                self.build_error = None
            except Exception as e:  # noqa: BLE001  (reported in /health; the loop keeps ticking)
                self.build_error = f"{type(e).__name__}: {e}"

        self._builder = threading.Thread(target=build, name="session-builder", daemon=True)
        self._builder.start()

    def _take_built(self) -> bool:
        with self._built_lock:
            built, self._built = self._built, None
        if built is None:
            return False
        s, ctrl, agent, self._lights = built
        # The supervisor and the policy join on the loop thread: they are the loop's.
        s.supervisor = self.sup
        self.sup.reset(s.route, ctrl)
        s._need_priv = s.agent.privileged  # the live supervisor is a person: no look-ahead
        s.set_policy(self.model.policy if self.model is not None else None)  # and its fusion
        s.gate = self.cfg.gate
        self.session = s
        self._episode += 1
        self._deadman_since = None
        self.recorder.put(Begin({
            "route": s.route.id, "agent": agent, "supervisor": self.cfg.supervisor,
            "mode": "live", "seed": self.cfg.seed, "model_version_id": self.served_version(),
        }))  # fmt: skip
        return True

    def _close_episode(self, aborted: str | None = None) -> None:
        s, self.session = self.session, None
        if s is None:
            return
        res = s.result()
        if aborted is None:
            self.recorder.put(Finish(res))
            self.stats.episodes_finished += 1
        else:
            self.recorder.put(Abort(aborted))
        if self.on_episode is not None:
            out = res.to_json()
            out["status"] = "finished" if aborted is None else "aborted"
            self.on_episode(out)

    def _restart(self, reason: str, next_route: bool = False) -> None:
        # The reset is stored with the episode it ends (an open intervention gets its close).
        self._move("reset", reason, self._frame())
        self._close_episode(aborted=None if next_route else reason)
        if next_route:
            self._route_i = (self._route_i + 1) % len(self.playlist)
        self._request_build()

    # -- the tick -----------------------------------------------------------------------------

    def _frame(self) -> int:
        return self.session.world.frame if self.session is not None else 0

    def _move(self, event: str, detail: str | None, frame: int) -> bool:
        """Apply one event to the phase; illegal ones are counted and dropped."""
        src = self.sup.phase
        try:
            dst = transition(src, event)
        except IllegalTransition:
            self.stats.illegal_requests += 1
            return False
        self.sup.phase = dst
        if dst != src:
            self._phase_reason = detail
        if self.session is not None and (dst != src or event == "prompt"):
            t = self.session.world.time
            self.recorder.put(EventMsg(Transition(frame, t, event, src, dst, detail)))
        return True

    def _apply_commands(self) -> None:
        for cmd, kw in self.commands.consume():
            if cmd == "pause":
                self.paused = True
            elif cmd == "resume":
                self.paused = False
            elif cmd == "reset":
                self._restart("reset")
            elif cmd == "configure":
                if kw.get("playlist"):
                    self.playlist, self._route_i = list(kw["playlist"]), 0
                if kw.get("route"):
                    r = kw["route"]
                    if r not in self.playlist:
                        self.playlist.insert(self._route_i + 1, r)
                    self._route_i = self.playlist.index(r)
                if kw.get("agent"):
                    self.agent = kw["agent"]
                self._restart("reconfigured")
            elif cmd == "model":
                self._swap(kw.get("model"))

    def _swap(self, m: LoadedModel | None) -> None:
        self.model = m
        self.stats.swaps += 1
        if self.session is not None:
            self.session.set_policy(m.policy if m is not None else None)

    def _apply_controls(self) -> None:
        pend = self.controls.consume()
        frame = self._frame()
        handed_at = None
        for event, detail, t_req in pend.events:
            if event == "prompt":
                try:
                    cmd = parse_prompt(detail or "")
                except ValueError:
                    self.stats.illegal_requests += 1
                    continue
                if self._move("prompt", detail, frame):
                    self.sup.start_prompt(detail or "", cmd)
            elif self._move(event, detail, frame):
                if event in ("takeover", "rearm"):
                    handed_at = t_req
                elif event == "deadman":  # requested: the driving client went away
                    self.stats.deadman_stops += 1
                    self.controls.neutral(before=self.controls.clock())
        self._input_seq = pend.input_seq
        self.sup.latency = None if pend.rtt is None else pend.rtt / 2 + self.period / 2
        if handed_at is not None:
            # Control changed hands: an input state older than the request is stale, and the
            # deadman clock starts now (a takeover queued while a world loads is not silence).
            self.controls.neutral(before=handed_at)
            self.sup.human = pend.human if pend.input_at >= handed_at else HumanInput()
            return
        self.sup.human = pend.human
        if self.sup.phase == Phase.MANUAL:
            silent = self.controls.clock() - pend.last_input
            # Trip on the frame that would run past the window: the brake lands within it.
            if silent + self.period > self.cfg.deadman_s:
                self._move("deadman", f"no input for {silent * 1e3:.0f} ms", frame)
                self.stats.deadman_stops += 1
                self.controls.neutral(before=self.controls.clock())

    def _run(self) -> None:
        nxt = time.monotonic()
        self._input_seq = 0
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self._tick()
                self._tick_errors = 0
            except Exception as e:  # noqa: BLE001
                # A tick that raises (a policy's NaN, a world bug) ends the episode, not the
                # server: it is recorded as aborted and the next one is built. A model that
                # keeps failing is dropped (the base agent drives on).
                self.tick_error = f"{type(e).__name__}: {e}"
                self._tick_errors += 1
                try:
                    if self._tick_errors >= 3 and self.model is not None:
                        self.tick_error += " (3 in a row: the model was dropped)"
                        self._swap(None)
                    self._restart(f"error: {type(e).__name__}"[:32])
                except Exception as e2:  # noqa: BLE001  (the loop itself must survive)
                    self.tick_error += f"; recovering failed too: {type(e2).__name__}: {e2}"
                    self.session = None
                    self._request_build()
            dt = time.monotonic() - t0
            st = self.stats
            st.ticks += 1
            st.tick_s.append(dt)
            if self.on_tick is not None:
                self.on_tick(self.latest.get(), dt)
            nxt += self.period
            now = time.monotonic()
            st.recent.append((now, now > nxt))
            if now > nxt:
                st.overruns += 1
                snap = self.latest.get()
                st.slow.append({"tick": st.ticks, "frame": snap.frame, "ms": round(dt * 1e3, 1),
                                "state": snap.state, "mode": snap.mode})  # fmt: skip
                nxt = now  # restart the schedule from now: never burst to catch up
            else:
                self._stop.wait(nxt - now)
            t_r, n_r = self._t_rate
            if now - t_r >= 1.0:
                st.rate_hz = round((st.ticks - n_r) / (now - t_r), 2)
                self._t_rate = (now, st.ticks)

    def _tick(self) -> None:
        took, m = self.mailbox.take()
        if took:
            self._swap(m)
        self._apply_commands()
        if self.session is None and not self._take_built():
            self.latest.set(self._blank("loading"))
            return
        if self.paused:
            # Requests wait for the resume (they were answered "requested"); a supervisor who
            # went quiet meanwhile meets the deadman on the first frame after it.
            self.latest.set(self._snap(None, "paused"))
            return
        self._apply_controls()
        s = self.session
        assert s is not None
        rec = s.step()
        if rec is None:  # max_steps or the route ended on the previous frame
            self._restart("ended", next_route=True)
            return
        self.stats.steps += 1
        if rec.intervention != "none":
            self.stats.intervention_frames += 1
        self._last_obs = rec.observation
        self.recorder.put(FrameMsg(rec, self.served_version()))
        # The trigger's alert and a finished prompt move the phase for the next frame.
        nf = rec.frame + 1
        if self.sup.phase == Phase.AUTONOMOUS and self.sup.alert:
            why = f"MOBC asks ({rec.request})" if rec.request else f"T={rec.trigger.T:.2f}"
            self._move("alert", why, nf)
        elif self.sup.phase == Phase.TAKEOVER_REQUESTED and not self.sup.alert:
            self._move("clear", None, nf)
        elif self.sup.phase == Phase.PROMPT and self.sup.prompt_done:
            self._move("done", self.sup.prompt_status, nf)
        self.latest.set(self._snap(rec, "running"))
        if s.done:
            self._restart("ended", next_route=True)

    def _snap(self, rec: FrameRecord | None, state: str) -> Snapshot:
        s = self.session
        assert s is not None
        w = s.world
        sc = w.score
        base = dict(
            tick=self.stats.ticks, state=state, episode=self._episode, route=s.route.id,
            agent=self.agent, mode=self.sup.phase.value, frame=w.frame, t=round(w.time, 3),
            ds=round(sc.ds, 3), rc=round(sc.rc, 3), is_=round(sc.infraction_score, 4), model_version=self.served_version(),
            model=self.model.label if self.model else None, input_seq=self._input_seq,
            infractions=len(sc.infractions), wall=time.monotonic(),
            latency_ms=None if self.sup.latency is None else round(self.sup.latency * 1e3, 1),
            speed_capped=self.sup.speed_capped, mode_reason=self._phase_reason,
        )  # fmt: skip
        if rec is not None:
            o, tr = rec.observation, rec.trigger
            m = o.motion
            base.update(
                speed=round(m.speed, 3), heading=round(m.heading, 4), x=round(m.x, 3),
                y=round(m.y, 3), T=round(float(tr.T), 4),
                t_terms=(float(tr.obstacle), float(tr.path), float(tr.state)),
                alert=self.sup.alert, request=rec.request, p_to=rec.p_to,
                uncertainty=rec.uncertainty,
                instruction=rec.instruction, a_base=_a(rec.a_base), a_mobc=_a(rec.a_mobc),
                vehicles=tuple(
                    (float(v.position[0]), float(v.position[1]), float(v.heading), v.LENGTH,
                     v.WIDTH, float(v.speed)) for v in w.road.vehicles if v is not w.ego
                ),
                lights=tuple((x, y, w.road.light_state(k) or "green") for k, x, y in self._lights),
                a_human=_a(rec.a_human), a_exec=_a(rec.a_exec),
                desired=tuple((float(x), float(y)) for x, y in getattr(w, "desired_points", ())),
                lane=int(w.ego.lane_index[2]) if w.ego.lane_index else None,
                # The cameras render BGR (OpenCV); the dashboard and the cockpit take RGB.
                views=tuple(np.ascontiguousarray(v[..., ::-1]) for v in o.cameras.views())
                if o.cameras is not None else None,
            )  # fmt: skip
        else:
            prev = self.latest.get()
            base.update(
                speed=prev.speed, heading=prev.heading, x=prev.x, y=prev.y, views=prev.views,
                instruction=prev.instruction,
            )  # fmt: skip
        return Snapshot(**base)


def _light_posts(world) -> list[tuple[tuple[str, str], float, float]]:
    """(road key, x, y) of each signalised approach's stop line (static per route)."""
    out = []
    for key in getattr(world.road, "light_of", {}):
        lane = world.road.network.get_lane((key[0], key[1], 0))
        x, y = lane.position(lane.length, 0.0)
        out.append((key, float(x), float(y)))
    return out


def _a(a) -> tuple[float, float, float] | None:
    if a is None:
        return None
    return (round(a.steer, 4), round(a.throttle, 4), round(a.brake, 4))
