"""Live supervision: who drives, as a phase enum with an explicit transition table, and the
locked request/consume object between the input threads and the loop thread.

The shape follows lerobot's ``rollout/strategies/dagger.py``: input threads (REST routes on the
event loop, the control WebSocket, viser callbacks) only **request**, through
:class:`ControlEvents`; the loop thread **consumes** the pending requests at the top of each
tick and is the only one to change the :class:`Phase`, through :func:`transition` and the
:data:`TRANSITIONS` table. Every transition is a :class:`Transition`, stored with its frame.

Phases::

    AUTONOMOUS --alert--> TAKEOVER_REQUESTED --clear--> AUTONOMOUS
    AUTONOMOUS | TAKEOVER_REQUESTED | PROMPT --takeover--> MANUAL
    AUTONOMOUS | TAKEOVER_REQUESTED | MANUAL | PROMPT --prompt--> PROMPT
    MANUAL | PROMPT --release--> AUTONOMOUS;  PROMPT --done--> AUTONOMOUS
    MANUAL --deadman--> DEADMAN --rearm--> MANUAL
    any --reset--> AUTONOMOUS (a new episode)

**Deadman.** In MANUAL the supervisor's input must keep arriving (a changed key state or a
heartbeat). After :data:`DEADMAN_S` without it the car brakes to a stop (DEADMAN) and stays
stopped, whatever arrives, until the supervisor re-arms. A release is refused in DEADMAN: the
supervisor first re-arms (and so shows they are there), then hands back.

**Latency.** The control WebSocket pings its client every second and measures the round trip;
the input-to-actuation latency is estimated as half of it plus half a tick (the mean wait for
the next tick). Above :data:`LATENCY_LIMIT_S` manual driving is capped at
:data:`LATENCY_SPEED_CAP` (no throttle above it, a light brake well above it), as the
teleoperation literature advises for delayed links: the supervisor still steers and brakes.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

from sim.agents.controller import CommandController
from sim.agents.parser import UNDERSTOOD, UnknownCommand, parse
from sim.hil.supervisors import Intervention
from sim.hil.trigger import TriggerValue
from sim.road.routes import BuiltRoute
from sim.world.control import Action
from sim.world.core import Observation

DEADMAN_S = 0.5
"""Longest silence of the supervisor's input during manual control [s]."""
PROMPT_MIN_S = 3.0
"""A prompt holds control at least this long [s]: "slow down" or "stop" is done for the
controller at once, but the supervisor asked for a behaviour, not a one-frame blip."""
BRAKE = Action(steer=0.0, throttle=0.0, brake=1.0)
LATENCY_LIMIT_S = 0.3
"""Input-to-actuation latency above which manual driving is speed-capped [s]."""
LATENCY_SPEED_CAP = 5.0
"""The manual speed cap on a slow link [m/s] (18 km/h)."""
RTT_VALID_S = 3.0
"""A round-trip measurement older than this no longer counts [s] (pings come every second)."""
"""What the car does once the deadman has tripped: full brake, wheel straight."""


class Phase(StrEnum):
    AUTONOMOUS = "autonomous"
    """Base agent + MOBC (eq. 4) drive."""
    TAKEOVER_REQUESTED = "takeover_requested"
    """T is over the threshold: the dashboard alerts; the policy still drives."""
    MANUAL = "manual"
    """The supervisor steers and works the pedals."""
    PROMPT = "prompt"
    """The command-following controller executes the supervisor's high-level command."""
    DEADMAN = "deadman"
    """Manual input stopped: braking to a stop until the supervisor re-arms."""


EVENTS = ("alert", "clear", "takeover", "prompt", "release", "done", "deadman", "rearm", "reset")
"""Everything that can move the phase."""
SUPERVISOR_EVENTS = ("takeover", "prompt", "release", "rearm")
"""The moves a supervisor makes (``/api/control/<event>``, the WebSocket, the pages); the
others are the loop's own (T's alert and its clearing, a prompt done, the deadman) and reset,
which every phase allows."""

_P = Phase
TRANSITIONS: dict[tuple[Phase, str], Phase] = {
    (_P.AUTONOMOUS, "alert"): _P.TAKEOVER_REQUESTED,
    (_P.TAKEOVER_REQUESTED, "clear"): _P.AUTONOMOUS,
    (_P.AUTONOMOUS, "takeover"): _P.MANUAL,
    (_P.TAKEOVER_REQUESTED, "takeover"): _P.MANUAL,
    (_P.PROMPT, "takeover"): _P.MANUAL,
    (_P.AUTONOMOUS, "prompt"): _P.PROMPT,
    (_P.TAKEOVER_REQUESTED, "prompt"): _P.PROMPT,
    (_P.MANUAL, "prompt"): _P.PROMPT,
    (_P.PROMPT, "prompt"): _P.PROMPT,
    (_P.MANUAL, "release"): _P.AUTONOMOUS,
    (_P.PROMPT, "release"): _P.AUTONOMOUS,
    (_P.PROMPT, "done"): _P.AUTONOMOUS,
    (_P.MANUAL, "deadman"): _P.DEADMAN,
    (_P.DEADMAN, "rearm"): _P.MANUAL,
    **{(p, "reset"): _P.AUTONOMOUS for p in Phase},
}
"""The only legal moves: (phase, event) -> next phase."""

HUMAN_PHASES = frozenset({Phase.MANUAL, Phase.PROMPT, Phase.DEADMAN})
"""Phases in which the supervisor, not the policy, drives (the frame is an intervention)."""


class IllegalTransition(ValueError):
    """An event that the current phase does not allow (HTTP 409)."""


def allowed(phase: Phase, event: str) -> bool:
    return (phase, event) in TRANSITIONS


def transition(phase: Phase, event: str) -> Phase:
    """The next phase, or :class:`IllegalTransition` naming what is allowed."""
    try:
        return TRANSITIONS[(phase, event)]
    except KeyError:
        # Only the supervisor's moves: the loop's own events are not something to send.
        legal = sorted(e for (p, e) in TRANSITIONS if p == phase and e in SUPERVISOR_EVENTS)
        raise IllegalTransition(
            f"cannot {event} while {phase.value}; allowed now: {', '.join(legal) or 'reset'}"
        ) from None


@dataclass(frozen=True)
class HumanInput(Action):
    """The supervisor's full input state (keyboard, wheel, gamepad), normalised like an
    :class:`sim.world.control.Action` (and checked by it: finite, in range)."""

    def action(self) -> Action:
        return Action(self.steer, self.throttle, self.brake)


@dataclass(frozen=True)
class Transition:
    """One phase change, as stored (``storage.models.SupervisionEvent``)."""

    frame: int
    """The frame the new phase applies from."""
    time: float
    """Simulation time [s]."""
    event: str
    src: Phase
    dst: Phase
    detail: str | None = None


@dataclass
class Pending:
    """What the loop takes from :class:`ControlEvents` at the top of a tick."""

    events: list[tuple[str, str | None, float]] = field(default_factory=list)
    """Requested events in arrival order: (event, detail (a prompt's text), request time on
    ``time.monotonic()``)."""
    human: HumanInput = field(default_factory=HumanInput)
    """The latest input state."""
    input_seq: int = 0
    """Sequence number of the latest input (a client's own, echoed back once applied)."""
    last_input: float = 0.0
    """``time.monotonic()`` of the latest input or heartbeat."""
    input_at: float = 0.0
    """``time.monotonic()`` of the latest input state (not heartbeats)."""
    rtt: float | None = None
    """The driving client's latest measured round trip [s], if recent (:data:`RTT_VALID_S`)."""


class ControlEvents:
    """Locked request/consume object: many requesters, one consumer (the loop).

    ``clock`` gives every timestamp here, and the loop's deadman reads the same clock
    (:meth:`clock`); ``time.monotonic`` unless a test counts in ticks with its own."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self._events: deque[tuple[str, str | None, float]] = deque(maxlen=64)
        self._human = HumanInput()
        self._seq = 0
        self._last_input = self.clock()
        self._input_at = 0.0
        self._rtt: tuple[float, float] | None = None

    def request(self, event: str, detail: str | None = None) -> None:
        if event not in EVENTS:
            raise ValueError(f"unknown control event {event!r}")
        with self._lock:
            self._events.append((event, detail, self.clock()))

    def neutral(self, before: float) -> None:
        """From the loop, when control changes hands (a takeover or re-arm requested at
        ``before``, a deadman stop): forget an input state older than that, so a stale key (a
        release lost in a network stall, an action sent long before) is never applied; clients
        resend their full state on a mode change. The deadman clock restarts now."""
        with self._lock:
            if self._input_at < before:
                self._human = HumanInput()
            self._last_input = self.clock()

    def set_input(self, human: HumanInput, seq: int | None = None) -> None:
        with self._lock:
            self._human = human
            self._seq = seq if seq is not None else self._seq + 1
            self._last_input = self._input_at = self.clock()

    def heartbeat(self) -> None:
        with self._lock:
            self._last_input = self.clock()

    def report_rtt(self, rtt: float) -> None:
        """The driving client's measured round trip [s] (the control WebSocket's pings)."""
        if not 0.0 <= rtt < 60.0:
            raise ValueError(f"a round trip of {rtt} s is not a measurement")
        with self._lock:
            self._rtt = (rtt, self.clock())

    def consume(self) -> Pending:
        with self._lock:
            ev = list(self._events)
            self._events.clear()
            now = self.clock()
            rtt = self._rtt[0] if self._rtt and now - self._rtt[1] < RTT_VALID_S else None
            return Pending(ev, self._human, self._seq, self._last_input, self._input_at, rtt)


class Wheel:
    """One wheel: of the control WebSocket clients (browsers, bridges), one supervisor holds
    control; the others observe and may ask for it. A client claims the wheel by taking over
    or re-arming; it holds it until it releases or disconnects (then no more heartbeats come
    from the holder, and the deadman stops the car). While someone holds it, the others' input
    and heartbeats are not taken. (REST clients are scripts, not browsers: they are not
    arbitrated here.)"""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.holder: str | None = None
        self.requested_by: str | None = None

    def claim(self, client: str, phase: Phase) -> bool:
        with self._lock:
            if self.holder in (None, client) or phase not in HUMAN_PHASES:
                self.holder = client
                if self.requested_by == client:
                    self.requested_by = None
                return True
            return False

    def may_drive(self, client: str, phase: Phase) -> bool:
        with self._lock:
            return phase not in HUMAN_PHASES or self.holder in (None, client)

    def ask(self, client: str) -> None:
        with self._lock:
            if self.holder not in (None, client):
                self.requested_by = client

    def let_go(self, client: str) -> None:
        with self._lock:
            if self.holder == client:
                self.holder = None
            if self.requested_by == client:
                self.requested_by = None


def parse_prompt(text: str) -> str:
    """The controller command of a prompt; :class:`UnknownCommand` lists what is understood."""
    return parse(text)


class LiveSupervisor:
    """The person at the dashboard, as the ``supervisor`` of a ``sim.hil.episode.EpisodeSession``
    (the same protocol as the simulated supervisors): the loop thread sets :attr:`phase` and
    :attr:`human` from the consumed requests, and :meth:`step` turns them into this frame's
    intervention. It also raises the takeover alert: from the rule trigger T, or from the learned
    policy's own request when a robot gate is configured (``sim.hil.gate``)."""

    name = "human"
    privileged = False

    def __init__(self, threshold: float = 0.6) -> None:
        if not threshold > 0.0:
            raise ValueError("the takeover threshold must be > 0")
        self.threshold = threshold
        self.phase = Phase.AUTONOMOUS
        self.human = HumanInput()
        self.prompt_text: str | None = None
        self._pending_command: str | None = None
        self.prompt_done = False
        self.prompt_status: str | None = None
        self._prompt_since: float | None = None
        self.alert = False
        self.request: str | None = None
        """This frame's robot-gate request ('p_to' | 'uncertainty'), if any."""
        self.ctrl: CommandController | None = None
        self.latency: float | None = None
        """The estimated input-to-actuation latency [s] (None: not measured)."""
        self.speed_capped = False
        """This frame's manual action was capped for latency."""

    def reset(self, route: BuiltRoute, ctrl: CommandController | None = None) -> None:
        """A new episode; ``ctrl`` is a controller built for ``route`` already (building one
        indexes every lane: the live loop has it built off its thread)."""
        self.route = route
        self.ctrl = ctrl if ctrl is not None else CommandController(route)
        self.phase = Phase.AUTONOMOUS
        self.prompt_text, self._pending_command, self.prompt_done = None, None, False
        self.alert, self.request = False, None

    def start_prompt(self, text: str, command: str) -> None:
        """The loop accepted a prompt: the controller executes ``command`` from the next frame."""
        self.prompt_text, self._pending_command, self.prompt_done = text, command, False

    def step(
        self, obs: Observation, a_run: Action, trig: TriggerValue, request: str | None = None
    ) -> Intervention | None:
        self.request = request
        self.alert = self.threshold < trig.T or request is not None
        self.speed_capped = False
        if self.phase == Phase.MANUAL:
            a = self.human.action()
            v = obs.motion.speed
            if (
                self.latency is not None
                and self.latency > LATENCY_LIMIT_S
                and v > LATENCY_SPEED_CAP
            ):
                # A delayed link: no throttle above the cap, a light brake well above it.
                self.speed_capped = True
                brake = max(a.brake, 0.3 if v > LATENCY_SPEED_CAP + 1.0 else 0.0)
                a = Action(a.steer, 0.0, brake)
            return Intervention("manual", a)
        if self.phase == Phase.DEADMAN:
            return Intervention("manual", BRAKE)
        if self.phase == Phase.PROMPT:
            assert self.ctrl is not None
            m = obs.motion
            if self._pending_command is not None:
                self.ctrl.reset()
                lane = self.ctrl.lane_of(m.x, m.y, m.heading)
                self.ctrl.command(self._pending_command, lane, (m.x, m.y))
                self._pending_command, self._prompt_since = None, obs.time
            a = self.ctrl.drive(m.x, m.y, m.heading, m.speed, obs.perception)
            st = self.ctrl.state
            self.prompt_status = (
                f"{st.status}: {st.message}" if st and st.message else (st.status if st else None)
            )
            since = self._prompt_since if self._prompt_since is not None else obs.time
            held = obs.time - since >= PROMPT_MIN_S
            self.prompt_done = st is not None and (
                st.status == "impossible" or (st.status == "done" and held)
            )
            return Intervention("prompt", a, self.prompt_text)
        return None


__all__ = [
    "BRAKE",
    "PROMPT_MIN_S",
    "DEADMAN_S",
    "EVENTS",
    "HUMAN_PHASES",
    "LATENCY_LIMIT_S",
    "LATENCY_SPEED_CAP",
    "TRANSITIONS",
    "UNDERSTOOD",
    "ControlEvents",
    "HumanInput",
    "IllegalTransition",
    "LiveSupervisor",
    "Pending",
    "Phase",
    "Transition",
    "UnknownCommand",
    "Wheel",
    "allowed",
    "parse_prompt",
    "transition",
]
