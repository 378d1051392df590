"""Episodes: drive one route with one agent, optionally supervised and with a learned policy,
yielding one frozen record per frame and returning the scored result.

Pure computation: no I/O and no sleeping, so the same runner serves evaluation, data collection
and (paced by the server) live supervision.

Per frame: the base agent proposes ``a_base``; a learned policy (if any) proposes its action and
P_to, and the arbitration (:mod:`sim.hil.fusion`) combines them: by default the paper's eq. 4,
``a = P_to * a_policy + (1 - P_to) * a_base``, or the gate; a policy that carries its own
``fusion`` setting (a model's manifest) is arbitrated by it unless one is passed. A supervisor's
action, when it intervenes, overrides both (``a_exec = a_human``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass
from typing import Protocol

from sim.agents.base import Agent, make_agent
from sim.hil.fusion import Arbiter, FusionConfig, beside, blend, resolve  # noqa: F401  (blend: eq. 4)
from sim.hil.gate import RobotGate
from sim.hil.noise import SteerNoise
from sim.hil.trigger import TriggerValue, from_plan
from sim.road.routes import BuiltRoute, get_route
from sim.world.control import Action
from sim.world.core import Observation, World, WorldConfig, observe


class LearnedPolicy(Protocol):
    """A learned policy (MOBC): ``act`` returns its action, P_to, and its uncertainty."""

    def reset(self) -> None: ...

    def act(self, observation: Observation) -> tuple[Action, float, float | None]: ...


@dataclass(frozen=True)
class FrameRecord:
    """One frame of an episode."""

    frame: int
    """Control step index (15 Hz)."""
    time: float
    """Simulation time [s]."""
    observation: Observation
    """What the policy saw (cameras present when rendered)."""
    a_base: Action
    """What the running base agent proposed."""
    a_mobc: Action | None
    """The learned policy's own proposal before eq. 4 (None without one)."""
    a_human: Action | None
    """What the supervisor commanded, or None when it did not intervene."""
    a_exec: Action
    """What was executed."""
    intervention: str
    """'none' | 'prompt' | 'manual'."""
    prompt: str | None
    """The prompt text of a prompt intervention."""
    trigger: TriggerValue
    """T and its three terms."""
    p_to: float | None
    """The learned policy's takeover probability (None without a learned policy)."""
    uncertainty: float | None
    """The learned policy's epistemic uncertainty (None without one)."""
    instruction: str
    """The current language instruction."""
    infractions: int
    """Infractions so far."""
    done: bool
    request: str | None = None
    """Why the learned policy asked for a takeover at this frame ('p_to' | 'uncertainty',
    :mod:`sim.hil.gate`), or None (no request, or no robot gate)."""
    authority: float | None = None
    """MOBC's weight on the steering this frame, 0..1 (:mod:`sim.hil.fusion`; None without a
    learned policy). With ``blend`` it is P_to; a ``side_yield`` frame has 0 here while MOBC's
    pedal weight (outside ``steer_only``) is the gate's."""


@dataclass(frozen=True)
class EpisodeResult:
    """The scored outcome of one route."""

    route: str
    agent: str
    supervisor: str | None
    seed: int
    ds: float
    rc: float
    is_: float
    completed: bool
    failure: str | None
    infractions: list[dict]
    steps: int
    duration_s: float
    """Simulated time [s]."""
    wall_s: float
    """Wall-clock time the episode took [s]."""
    intervention_frames: list[int]
    """Frames where the supervisor intervened."""
    interventions: int
    """Number of intervention segments (contiguous runs of intervention frames)."""
    p_to_mean: float | None = None
    """Mean of the learned policy's P_to over the frames (None without a learned policy)."""
    p_to_high: float | None = None
    """Share of frames with P_to > 0.5, where MOBC's action weighs more than the base's."""
    uncertainty_mean: float | None = None
    """Mean of the learned policy's epistemic uncertainty over the frames (None without a
    posterior: ``trainer.bayes``)."""
    uncertainty_max: float | None = None
    requests: int = 0
    """Robot-gate requests: contiguous runs of frames where the learned policy asked for a
    takeover (:mod:`sim.hil.gate`; 0 without a gate), counted also while a supervisor drives."""
    request_frames: int = 0
    """Frames with a robot-gate request."""
    attended_frames: int | None = None
    """Frames the simulated supervisor looked at the scene (all of them when it watches;
    ``sim.hil.supervisors`` attention), None without one."""
    mobc_share: float | None = None
    """Share of frames on which MOBC held the steering (authority > 0.5, :mod:`sim.hil.fusion`;
    a ``side_yield`` frame is the base's), None without a learned policy."""
    fusion: str | None = None
    """The arbitration used (``FusionConfig.describe``), None without a learned policy."""
    side_yields: int | None = None
    """Frames on which ``side_yield`` gave the base the steering MOBC held
    (:mod:`sim.hil.fusion`), None without a learned policy."""

    def to_json(self) -> dict:
        d = asdict(self)
        d["is"] = d.pop("is_")
        frames = d.pop("intervention_frames")
        d["interventions"] = {
            "count": d.pop("interventions"),
            "frames": len(frames),
            "frame_list": frames,
        }
        return d


# Eq. 4 (``sim.hil.fusion.blend``, re-exported here). **Brake fusion**: the brake is blended
# like steer and throttle; MOBC's own brake is already a decision (its brake head fires -> the
# regressed brake, throttle 0), so at P_to = 1 the car brakes as MOBC decided, at 0 as the base
# did, and in between the pedals mix linearly (``--brake-safe`` is the alternative).


class EpisodeSession:
    """One episode, a frame at a time: the runner behind :func:`run_episode`, the CLI and the
    live loop alike.

    ``step()`` advances one frame and returns its :class:`FrameRecord` (None once the episode
    is over); ``result()`` scores the episode *as it stands*, so a session stopped at any frame
    (a signal, a reset from the dashboard) still has its DS / RC / IS; ``done`` says whether
    the route ended."""

    def __init__(
        self,
        route: BuiltRoute | str,
        agent: Agent | str,
        supervisor=None,  # (sim.hil.supervisors.SimulatedSupervisor)
        policy: LearnedPolicy | None = None,
        seed: int = 0,
        config: WorldConfig | None = None,
        cameras: bool = False,
        max_steps: int | None = None,
        observer: Callable[[World], None] | None = None,
        noise: SteerNoise | None = None,
        gate: RobotGate | None = None,
        fusion: FusionConfig | None = None,
    ) -> None:
        self.route = get_route(route) if isinstance(route, str) else route
        self.agent = make_agent(agent, seed=seed) if isinstance(agent, str) else agent
        self.supervisor, self.policy, self.noise, self.gate = supervisor, policy, noise, gate
        self.seed, self.cameras, self.max_steps, self.observer = seed, cameras, max_steps, observer
        self.world = World(self.route, seed=seed, config=config)
        self._fusion = fusion  # an explicit setting outlives a swap of the policy
        self.arbiter = self._arbiter_for(policy)
        self._held = self._yields = 0
        self.agent.reset(self.route)
        if supervisor is not None:
            supervisor.reset(self.route)
        if policy is not None:
            policy.reset()
        if noise is not None:
            noise.reset(seed)
        self._t0 = time.perf_counter()
        self.steps = 0
        self._p_tos: list[float] = []
        self._uncs: list[float] = []
        self._iv_frames: list[int] = []
        self._segments = 0
        self._prev_iv = False
        self._requests = self._request_frames = 0
        self._prev_request = False
        # Simulated supervisors judge with privileged look-ahead; a live one (a person) does not.
        self._need_priv = self.agent.privileged or (
            supervisor is not None and getattr(supervisor, "privileged", True)
        )

    @property
    def done(self) -> bool:
        """The route ended (completed, failed or timed out) or ``max_steps`` was reached."""
        return self.world.done or (self.max_steps is not None and self.steps >= self.max_steps)

    def set_policy(self, policy) -> None:
        """Put ``policy`` in (None: the base alone), as the live loop does when an episode starts
        and on a hot swap: the arbitration follows the new model's own fusion setting (its
        manifest) unless the session was given one, so a model drives live as it was validated."""
        self.policy = policy
        self.arbiter = self._arbiter_for(policy)
        if policy is not None:
            policy.reset()

    def _arbiter_for(self, policy) -> Arbiter:
        """The session's fusion if it was given one, else the model's own (its manifest);
        a given ``tau_share`` defers to the thresholds the model chose (``fusion.resolve``)."""
        return Arbiter(resolve(self._fusion, getattr(policy, "fusion", None)), self.world.dt)

    def step(self) -> FrameRecord | None:
        """One frame: base action, learned policy and eq. 4, supervisor, world step."""
        if self.done:
            return None
        world, ag, supervisor, policy = self.world, self.agent, self.supervisor, self.policy
        if self.observer is not None:
            self.observer(world)
        render = self.cameras or ag.needs_cameras or (policy is not None)
        full = observe(world, cameras=render, privileged=self._need_priv)
        obs = full if ag.privileged else _unprivileged(full)
        a_base = ag.act(obs)
        trig = from_plan(full.plan, full.motion.speed)
        p_to = unc = a_pol = request = authority = None
        a_run = a_base
        if policy is not None:
            a_pol, p_to, unc = policy.act(_unprivileged(full))
            sides = (False, False)
            if self.arbiter.config.side_yield is not None:
                sides = beside(full.perception, full.motion)
            a_run = self.arbiter(a_pol, a_base, p_to, sides)
            authority = self.arbiter.authority
            self._held += authority > 0.5
            self._yields += self.arbiter.yielded
            self._p_tos.append(p_to)
            if unc is not None:
                self._uncs.append(unc)
            if self.gate is not None:
                request = self.gate.request(p_to, unc)
        if request is not None:
            self._request_frames += 1
            self._requests += not self._prev_request
        self._prev_request = request is not None
        iv = supervisor.step(full, a_run, trig, request) if supervisor is not None else None
        a_exec = iv.action if iv is not None else a_run
        if self.noise is not None and iv is None:
            a_exec = self.noise(a_exec, world.time, world.dt)
        frame, t = world.frame, world.time
        world.step(a_exec)
        self.steps += 1
        if iv is not None:
            self._iv_frames.append(frame)
            if not self._prev_iv:
                self._segments += 1
        self._prev_iv = iv is not None
        return FrameRecord(
            frame=frame,
            time=t,
            observation=obs,
            a_base=a_base,
            a_mobc=a_pol,
            a_human=iv.action if iv is not None else None,
            a_exec=a_exec,
            intervention=iv.kind if iv is not None else "none",
            prompt=iv.prompt if iv is not None else None,
            trigger=trig,
            p_to=p_to,
            uncertainty=unc,
            instruction=obs.instruction.text,
            infractions=len(world.score.infractions),
            done=world.done,
            request=request,
            authority=authority,
        )

    def result(self) -> EpisodeResult:
        """The episode scored as it stands (final once :attr:`done`)."""
        world, p_tos = self.world, self._p_tos
        sc = world.score
        return EpisodeResult(
            route=self.route.id,
            agent=self.agent.name,
            supervisor=getattr(self.supervisor, "name", None),
            seed=self.seed,
            ds=round(sc.ds, 3),
            rc=round(sc.rc, 3),
            is_=round(sc.infraction_score, 4),
            completed=sc.completed,
            failure=sc.failure,
            infractions=sc.to_dict()["infractions"],
            steps=self.steps,
            duration_s=round(world.time, 3),
            wall_s=round(time.perf_counter() - self._t0, 3),
            intervention_frames=list(self._iv_frames),
            interventions=self._segments,
            p_to_mean=round(sum(p_tos) / len(p_tos), 4) if p_tos else None,
            p_to_high=round(sum(p > 0.5 for p in p_tos) / len(p_tos), 4) if p_tos else None,
            uncertainty_mean=round(sum(self._uncs) / len(self._uncs), 5) if self._uncs else None,
            uncertainty_max=round(max(self._uncs), 5) if self._uncs else None,
            requests=self._requests,
            request_frames=self._request_frames,
            attended_frames=getattr(self.supervisor, "attended_frames", None),
            mobc_share=round(self._held / len(p_tos), 4) if p_tos else None,
            fusion=self.arbiter.config.describe() if self.policy is not None else None,
            side_yields=self._yields if p_tos else None,
        )


def run_episode(
    route: BuiltRoute | str,
    agent: Agent | str,
    supervisor=None,  # (sim.hil.supervisors.SimulatedSupervisor)
    policy: LearnedPolicy | None = None,
    seed: int = 0,
    config: WorldConfig | None = None,
    cameras: bool = False,
    max_steps: int | None = None,
    observer: Callable[[World], None] | None = None,
    noise: SteerNoise | None = None,
    gate: RobotGate | None = None,
    fusion: FusionConfig | None = None,
) -> Generator[FrameRecord, None, EpisodeResult]:
    """Yield a :class:`FrameRecord` per frame; the generator's return value is the result
    (an :class:`EpisodeSession` driven to the end).
    ``observer`` sees the world before each step (for renderers and viewers; read-only).
    ``noise`` perturbs the executed steer while no human intervenes (expert data collection,
    :mod:`sim.hil.noise`); ``a_base`` stays the agent's own action. ``gate`` lets the learned
    policy request takeovers (:mod:`sim.hil.gate`)."""
    session = EpisodeSession(
        route,
        agent,
        supervisor,
        policy,
        seed,
        config,
        cameras,
        max_steps,
        observer,
        noise,
        gate,
        fusion,
    )
    while (rec := session.step()) is not None:
        yield rec
    return session.result()


def _unprivileged(obs: Observation) -> Observation:
    if obs.privileged is None:
        return obs
    from dataclasses import replace

    return replace(obs, privileged=None)


class EpisodeStopped(Exception):
    """The episode was stopped before it ended (its ``stop`` event was set)."""


def drive(
    gen: Generator[FrameRecord, None, EpisodeResult],
    on_frame: Callable[[FrameRecord], None] | None = None,
    stop: threading.Event | None = None,
) -> EpisodeResult:
    """Consume an episode generator and return its result. ``stop`` is checked before every
    frame; once it is set the episode is closed and :class:`EpisodeStopped` raised."""
    while True:
        if stop is not None and stop.is_set():
            gen.close()
            raise EpisodeStopped("the episode was stopped before it ended")
        try:
            rec = next(gen)
        except StopIteration as done:
            return done.value
        if on_frame is not None:
            on_frame(rec)


def run_route(
    route: BuiltRoute | str,
    agent: Agent | str,
    seed: int = 0,
    config: WorldConfig | None = None,
    supervisor=None,
    on_frame: Callable[[FrameRecord], None] | None = None,
    max_steps: int | None = None,
    cameras: bool = False,
    observer: Callable[[World], None] | None = None,
    stop: threading.Event | None = None,
    policy: LearnedPolicy | None = None,
    gate: RobotGate | None = None,
    fusion: FusionConfig | None = None,
) -> EpisodeResult:
    """Drive ``route`` with ``agent`` (optionally supervised, optionally with a learned policy
    through eq. 4) until it ends (or ``stop`` is set: :class:`EpisodeStopped`)."""
    gen = run_episode(
        route,
        agent,
        supervisor=supervisor,
        policy=policy,
        seed=seed,
        config=config,
        max_steps=max_steps,
        cameras=cameras,
        observer=observer,
        gate=gate,
        fusion=fusion,
    )
    return drive(gen, on_frame, stop)
