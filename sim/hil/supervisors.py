"""Simulated supervisors: stand-ins for human supervisors in experiments and tests (never in
the product, where the supervisor is a person at the dashboard).

A supervisor watches with privileged look-ahead (it reads the world, as a person watching the
cameras and the map would judge the scene) and intervenes:

* **when**: the trigger T exceeds its threshold, or it foresees an infraction: a red light it
  will not stop for (with ``holds_red``, also one it would move off through from a standstill),
  a manoeuvre being missed (the car is leaving the planned path), or a collision (the
  current trajectory's clearance over the 4 s horizon falls below 1 m while the desired
  trajectory's stays at least 2 m larger; the same clearances as the trigger, so a stopped car
  on the planned lane is seen as well as one off it);
* **after** its reaction time (experienced ~0.3 s, inexperienced ~0.8 s);
* **how**: a *prompt* (a high-level command executed by the command-following controller) when a
  manoeuvre instruction is about to be missed and there is still room to make it, otherwise
  *manual* control: the expert's action plus the profile's steering and pedal noise;
* **release**: it hands control back once the situation is resolved (T back under half the
  threshold and no foreseen infraction) for its release delay (inexperienced ones release later);
* **attention**: ``watch`` (the paper's human-gated supervision: it watches every frame) or
  ``requests`` (robot-gated: it looks only when called, by T over its threshold or by the
  learned policy's request, :mod:`sim.hil.gate`, and keeps looking for :data:`ATTEND_S` after
  the last call). A call is not an order: looking, it takes over on what it sees (its
  foresight or T, as when watching), and a call on a scene it judges fine costs it attention,
  not control. :attr:`SimulatedSupervisor.attended_frames` counts the frames it looked;
* **budget**: at most ``budget`` intervention frames per episode (0 / 1500 / 3000 / 4500 /
  None = unlimited, the paper's duration ablation); or, with a ``pool`` (any object whose
  ``take()`` spends one frame and says whether one was left, e.g. ``sim.jobs.SharedCounter``),
  a cap shared by every episode of a collection (``hilobc collect --budget``). Once it is
  spent the supervisor only watches.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sim.agents.controller import BRANCH_COMMANDS, CommandController
from sim.agents.expert import (
    HARD_DECEL,
    ExpertAgent,
    safety_brake,
    stopping_need,
    trajectory_leader,
)
from sim.hil.trigger import TriggerValue
from sim.road.plan import CLEARANCE_CAP
from sim.road.routes import BuiltRoute
from sim.vocab import INTERVENTIONS
from sim.world.control import BRAKE_DECEL, THROTTLE_ACCEL, Action
from sim.world.core import Observation

BUDGETS = (0, 1500, 3000, 4500, None)
ATTENTION = ("watch", "requests")
"""What a simulated supervisor acts on (module docstring)."""
ATTEND_S = 2.0
"""How long a called-in supervisor keeps looking after the last call [s]."""


class FramePool(Protocol):
    """A budget of intervention frames shared across episodes."""

    def take(self) -> bool: ...


COLLISION_CLEARANCE = 1.0
"""A collision is foreseen when the current trajectory's clearance falls below this [m]."""
TTC_TAKEOVER = 3.0
"""... or when the time to contact with the leader falls below this [s] while the policy does
not brake as hard as stopping needs (a margin for the reaction time and the brake)."""
TAKEOVER_DECEL = 3.0
"""... and stopping needs more than this [m/s^2]: a leader merely closing in is no concern."""
GRACE_S = 0.4
"""A concern that lapses for less than this [s] keeps its reaction timer running: flickering
concerns (a term of T dipping under the threshold for a frame) do not restart the clock."""


@dataclass(frozen=True)
class SupervisorProfile:
    name: str
    reaction_s: float
    """Delay from noticing to acting [s]."""
    threshold: float
    """Trigger threshold on T."""
    steer_noise: float
    """Std of steering noise on manual control (normalised units)."""
    pedal_noise: float
    """Std of throttle/brake noise on manual control."""
    release_s: float
    """How long the situation must stay resolved before handing back [s]."""
    holds_red: bool = False
    """Whether it keeps control at a red light, standing, while the base would move off (until
    green). Without it the red-light concern needs 2 m/s, so it can hand back a stopped car to
    a base that then creeps over the line (session 30: 4 of weak's 5 supervised red lights on
    dev routes)."""


PROFILES = {
    "experienced": SupervisorProfile("experienced", 0.3, 0.6, 0.02, 0.03, 0.6),
    "inexperienced": SupervisorProfile("inexperienced", 0.8, 0.9, 0.08, 0.10, 1.8),
    # Session 30's experiment: experienced, holding red lights. It raised every supervised
    # ceiling, and weak's fresh loop under it promoted none of three rounds (all refused on
    # IS), so the loop's default stays "experienced" (docs/measured.md).
    "experienced-red-hold": SupervisorProfile(
        "experienced-red-hold", 0.3, 0.6, 0.02, 0.03, 0.6, holds_red=True
    ),
}


@dataclass(frozen=True)
class SupervisorEvent:
    """What the supervisor noticed or did, and when (for tests and logs)."""

    time: float
    """Simulation time [s]."""
    kind: str
    """'concern' (it noticed something), 'takeover' or 'release'."""
    detail: str
    """The concern ('trigger', 'collision', 'red_light', ...), the mode, or why it released."""


@dataclass(frozen=True)
class Intervention:
    """What the supervisor does at one frame."""

    kind: str
    """'manual' or 'prompt'."""
    action: Action
    """a_human: the supervisor's action (for a prompt, what the controller executes)."""
    prompt: str | None = None
    """The prompt text, for prompt interventions."""

    def __post_init__(self) -> None:
        if self.kind not in INTERVENTIONS[1:]:
            raise ValueError(
                f"intervention kind must be one of {INTERVENTIONS[1:]}, got {self.kind!r}"
            )


def make_supervisor(
    name: str,
    budget: int | None = None,
    seed: int = 0,
    pool: FramePool | None = None,
    attention: str = "watch",
) -> SimulatedSupervisor:
    """A supervisor by profile name; unknown names raise ``KeyError`` listing the known ones."""
    if name not in PROFILES:
        raise KeyError(f"unknown supervisor {name!r}; known: {', '.join(PROFILES)}")
    if budget is not None and budget < 0:
        raise ValueError("budget must be >= 0 or None (unlimited)")
    return SimulatedSupervisor(PROFILES[name], budget, seed, pool, attention)


class SimulatedSupervisor:
    """A simulated supervisor (see module docstring)."""

    def __init__(
        self,
        profile: SupervisorProfile,
        budget: int | None = None,
        seed: int = 0,
        pool: FramePool | None = None,
        attention: str = "watch",
    ) -> None:
        if attention not in ATTENTION:
            raise ValueError(f"attention must be one of {ATTENTION}, got {attention!r}")
        self.attention = attention
        self.profile = profile
        self.budget = budget
        self.pool = pool
        self.seed = seed
        self.name = profile.name

    def reset(self, route: BuiltRoute) -> None:
        self.route = route
        self.expert = ExpertAgent()
        self.expert.reset(route)
        self.ctrl = CommandController(route)
        self.rng = np.random.default_rng(
            [self.seed, zlib.crc32(route.id.encode()), zlib.crc32(self.name.encode())]
        )
        self.frames_used = 0
        self.pool_spent = False
        self.active: Intervention | None = None
        self._mode: str | None = None
        self._prompt: str | None = None
        self._concern_since: float | None = None
        self._last_concern = -1.0
        self._attend_until = -1.0
        self.attended_frames = 0
        """Frames it looked at the scene (all of them when it watches)."""
        self._resolved_since: float | None = None
        self._active_since = 0.0
        self.events: list[SupervisorEvent] = []

    # -- judgement ---------------------------------------------------------------------

    def _foresee(self, obs: Observation, a_base: Action) -> str | None:
        """A privileged guess at the infraction the car is heading for, or None."""
        w = obs.privileged
        q = obs.plan
        v = obs.motion.speed
        if q.light_ahead == "red" and q.light_distance > 0:
            stop_dist = v * v / (2 * 5.0) + 2.0
            # A profile that holds the red light also counts standing at it while the base would
            # move off: released there, a base that has chosen to run the light creeps over the
            # line between takeovers (session 30, docs/measured.md).
            moving_off = v > 2.0 or (self.profile.holds_red and a_base.throttle > 0.05)
            if q.light_distance < stop_dist + 10.0 and a_base.brake < 0.2 and moving_off:
                return "red_light"
        if abs(q.e_path) > 1.8 or abs(q.heading_error) > 0.5 and v > 2.0:
            return "off_route"
        # The present motion (braking included: sim/road/plan.py) makes contact within the horizon
        # while the plan's trajectory would not, on the planned lane or off it.
        if q.d < COLLISION_CLEARANCE and q.d_min - q.d > 0.5:
            return "collision"
        if w is not None and self._closing_unsafely(w, obs, a_base, TAKEOVER_DECEL, TTC_TAKEOVER):
            return "collision"
        if (
            w is not None
            and w.ego.speed < 0.2
            and q.desired_speed > 3.0
            and q.d_min >= CLEARANCE_CAP
        ):
            return "stalled"
        return None

    def _closing_unsafely(
        self,
        w,
        obs: Observation,
        a_base: Action,
        min_need: float,
        ttc_max: float,
    ) -> bool:
        """The policy's action does not brake as hard as stopping behind the nearer of the
        plan's leader and the current trajectory's needs, with contact within ``ttc_max`` s
        (or stopping needing more than :data:`sim.agents.expert.HARD_DECEL`)."""
        v = float(w.ego.speed)
        g1, vl = self.expert._leader(w, obs.plan.s, v)
        need, ttc = stopping_need(g1, v - vl)
        need2, ttc2 = stopping_need(*trajectory_leader(w))
        need, ttc = max(need, need2), min(ttc, ttc2)
        if need <= min_need or (ttc > ttc_max and need <= HARD_DECEL):
            return False
        accel = THROTTLE_ACCEL * a_base.throttle - BRAKE_DECEL * a_base.brake
        return -accel < need

    def _pending_manoeuvre(self, obs: Observation) -> str | None:
        """The current instruction's command, if it is a manoeuvre still at least 20 m ahead."""
        ins = obs.instruction
        if ins.command in BRANCH_COMMANDS or ins.command.startswith("change_lane"):
            if ins.manoeuvre_s - obs.plan.s > 20.0:
                return ins.command
        return None

    def step(
        self,
        obs: Observation,
        a_base: Action,
        trig: TriggerValue,
        request: str | None = None,
    ) -> Intervention | None:
        """Decide this frame's intervention (None = let the policy drive). ``request`` is the
        learned policy's takeover request this frame (:mod:`sim.hil.gate`), if any: it calls a
        supervisor that attends to ``requests`` (a watching one sees the scene anyway)."""
        if obs.privileged is None:
            raise ValueError("simulated supervisors need observe(world, privileged=True)")
        t = obs.time
        p = self.profile
        expert_a = self.expert.act(obs)
        if self.attention == "requests" and (p.threshold < trig.T or request is not None):
            self._attend_until = t + ATTEND_S
        looking = (
            self.attention == "watch" or self.active is not None or t <= self._attend_until + 1e-9
        )
        self.attended_frames += looking  # counted with the budget spent too: it still looks
        if self.pool_spent or (self.budget is not None and self.frames_used >= self.budget):
            self.active = None
            return None
        concern = self._foresee(obs, a_base)
        if p.threshold < trig.T and concern is None:
            concern = "trigger"
        if self.active is None:
            if not looking:
                concern = None  # not called: it does not see what is coming
            if concern is None:
                if self._concern_since is not None and t - self._last_concern > GRACE_S:
                    self._concern_since = None
                return None
            self._last_concern = t
            if self._concern_since is None:
                self._concern_since = t
                self.events.append(SupervisorEvent(t, "concern", concern))
            # A frame is 1/15 s: the takeover lands on the first frame at least reaction_s later.
            if t - self._concern_since < p.reaction_s - 1e-9:
                return None
            cmd = (
                self._pending_manoeuvre(obs)
                if concern == "off_route" or concern == "trigger"
                else None
            )
            if cmd is not None:
                self._mode, self._prompt = "prompt", obs.instruction.text
                self.ctrl.reset()
                m = obs.motion
                self.ctrl.command(cmd, self.ctrl.lane_of(m.x, m.y, m.heading), (m.x, m.y))
            else:
                self._mode, self._prompt = "manual", None
            self._active_since = t
            self._resolved_since = None
            self.events.append(SupervisorEvent(t, "takeover", self._mode))
        # Intervening: act, then decide whether to release.
        if self._mode == "prompt":
            m = obs.motion
            a = self.ctrl.drive(m.x, m.y, m.heading, m.speed, obs.perception)
            done = self.ctrl.state is not None and self.ctrl.state.status in ("done", "impossible")
            iv = Intervention("prompt", a, self._prompt)
        else:
            a = Action.clipped(
                expert_a.steer + self.rng.normal(0.0, p.steer_noise),
                expert_a.throttle
                + (self.rng.normal(0.0, p.pedal_noise) if expert_a.throttle > 0 else 0.0),
                expert_a.brake
                + (self.rng.normal(0.0, p.pedal_noise) if expert_a.brake > 0 else 0.0),
            )
            # The safety layer after the noise: a noisy foot still brakes when it must.
            w = obs.privileged
            a = safety_brake(w, a, self.expert._leader(w, obs.plan.s, float(w.ego.speed)))
            done = False
            iv = Intervention("manual", a, None)
        # Resolved: nothing foreseen, T low, and either nothing near the planned trajectory or
        # the policy's own action keeps a safe gap to the leader (while the supervisor brakes,
        # T is low *because* it brakes: handing back to a policy that accelerates into the car
        # ahead, or brakes too gently for it, is no resolution).
        q = obs.plan
        road_clear = q.d_min >= CLEARANCE_CAP - 1e-6 or (
            a_base.brake > 0.05
            and not self._closing_unsafely(obs.privileged, obs, a_base, 0.5, 6.0)
        )
        resolved = concern is None and 0.5 * p.threshold > trig.T and road_clear
        if done or resolved:
            if self._resolved_since is None:
                self._resolved_since = t
        else:
            self._resolved_since = None
        if (
            self._resolved_since is not None
            and t - self._resolved_since >= p.release_s
            and t - self._active_since >= 1.0
        ):
            self.active = None
            self._mode = None
            self._concern_since = None
            self.events.append(SupervisorEvent(t, "release", "resolved" if resolved else "done"))
            return None
        if self.pool is not None and not self.pool.take():
            # The shared budget is spent (perhaps by another episode): hand back at once.
            self.active, self._mode, self._concern_since = None, None, None
            self.pool_spent = True
            self.events.append(SupervisorEvent(t, "release", "budget"))
            return None
        self.active = iv
        self.frames_used += 1
        return iv


__all__ = [
    "ATTENTION",
    "BUDGETS",
    "PROFILES",
    "Intervention",
    "SimulatedSupervisor",
    "SupervisorEvent",
    "make_supervisor",
]
