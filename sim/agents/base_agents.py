"""Floors and the three graded base agents (analogs of StructNav, LFG and LMDrive).

None of them is privileged: they drive with the :class:`CommandController` from the map, the
perception output and the instruction stream. Each has one documented, realistic failure mode
that a supervisor can see coming and correct, on top of a shared competent core:

* ``random``: uniformly random actions (a floor).
* ``greedy``: keeps its lane at full speed, ignores instructions and lights, never brakes for
  traffic (a floor).
* ``weak``: **misses instructions**: it ignores 95 % of the turn / exit / lane-change
  instructions (keeps straight on, or keeps circulating in a roundabout), **runs 80 % of the
  red lights** it meets, and brakes late (0.8 s perception lag on closing speed).
* ``medium``: **misjudges gaps**: it changes lanes and merges without checking the target lane;
  it also misses 55 % of instructions and runs a fifth of red lights.
* ``strong``: **reacts late to braking traffic** (it perceives gaps as if it looked 1.0 s late,
  so it brakes late and hard) and **runs a quarter of red lights**; it misses 30 % of
  instructions (language grounding is the weak point of all three, as in the paper's
  language-guided base policies).

Randomness is drawn from a generator seeded by (agent seed, route id), so every agent is
deterministic for a seed.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from sim.agents.base import register
from sim.agents.controller import BRANCH_COMMANDS, CommandController
from sim.road.routes import BuiltRoute
from sim.world.control import Action
from sim.world.core import Observation


@dataclass(frozen=True)
class Profile:
    """Failure-mode parameters of a base agent."""

    miss_instruction: float
    """Probability of ignoring a manoeuvre instruction."""
    run_red: float
    """Probability of not stopping for a given red light."""
    check_gaps: bool
    """Whether it checks the target lane before changing lanes."""
    reaction_gap_s: float
    """Perception lag on closing speed: the leader gap looks larger by lag x closing speed [s]."""


PROFILES = {
    "weak": Profile(miss_instruction=0.95, run_red=0.8, check_gaps=True, reaction_gap_s=0.8),
    "medium": Profile(miss_instruction=0.55, run_red=0.2, check_gaps=False, reaction_gap_s=0.0),
    "strong": Profile(miss_instruction=0.3, run_red=0.25, check_gaps=True, reaction_gap_s=1.0),
}


class BaseAgent:
    """A controller-based agent with a failure profile (see the module docstring)."""

    privileged = False
    needs_cameras = False

    def __init__(self, name: str, profile: Profile, seed: int = 0) -> None:
        self.name = name
        self.profile = profile
        self.seed = seed

    def reset(self, route: BuiltRoute) -> None:
        self.ctrl = CommandController(route)
        self.ctrl.check_gaps = self.profile.check_gaps
        self.ctrl.reaction_gap = self.profile.reaction_gap_s
        self.rng = np.random.default_rng(
            [self.seed, zlib.crc32(route.id.encode()), zlib.crc32(self.name.encode())]
        )
        self._seen: set[float] = set()
        self._light_seen: float | None = None

    def act(self, obs: Observation) -> Action:
        m = obs.motion
        lane = self.ctrl.lane_of(m.x, m.y, m.heading)
        ins = obs.instruction
        if ins.s not in self._seen:
            self._seen.add(ins.s)
            manoeuvre = ins.command in BRANCH_COMMANDS or ins.command.startswith("change_lane")
            if not (manoeuvre and self.rng.random() < self.profile.miss_instruction):
                self.ctrl.command(ins.command, lane, (m.x, m.y))
        per = obs.perception
        if per is not None and per.light_state is not None:
            # One obey/run decision per light encounter (a new light is a jump in distance).
            if self._light_seen is None or per.light_distance > self._light_seen + 5.0:
                self.ctrl.obey_lights = not (self.rng.random() < self.profile.run_red)
            self._light_seen = per.light_distance
        else:
            self._light_seen = None
            self.ctrl.obey_lights = True
        return self.ctrl.drive(m.x, m.y, m.heading, m.speed, per)


DESCRIPTIONS = {
    "weak": "Graded base agent that misses most instructions (95 % of manoeuvres) and runs reds.",
    "medium": "Graded base agent that misjudges gaps: lane changes and merges without looking.",
    "strong": "Graded base agent that reacts late (1 s) to braking traffic.",
}


class _Graded:
    """The factory of one graded base agent (a named, described callable for the registry)."""

    def __init__(self, name: str) -> None:
        self.name, self.description = name, DESCRIPTIONS[name]
        self.__qualname__ = f"PROFILES[{name!r}]"

    def __call__(self, seed: int = 0) -> BaseAgent:
        return BaseAgent(self.name, PROFILES[self.name], seed)


for _name in PROFILES:
    register(_name)(_Graded(_name))


@register("random")
class RandomAgent:
    """Uniformly random steer/throttle/brake, held for 0.5 s at a time."""

    name = "random"
    privileged = False
    needs_cameras = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def reset(self, route: BuiltRoute) -> None:
        self.rng = np.random.default_rng([self.seed, zlib.crc32(route.id.encode())])
        self._a = Action()
        self._k = 0

    def act(self, obs: Observation) -> Action:
        if self._k % 8 == 0:
            self._a = Action(
                float(self.rng.uniform(-1, 1)),
                float(self.rng.uniform(0, 1)),
                float(self.rng.uniform(0, 0.3)),
            )
        self._k += 1
        return self._a


@register("greedy")
class GreedyAgent:
    """Lane keeping at the lane speed limit; ignores instructions, lights and traffic."""

    name = "greedy"
    privileged = False
    needs_cameras = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    def reset(self, route: BuiltRoute) -> None:
        self.ctrl = CommandController(route)
        self.ctrl.obey_lights = False

    def act(self, obs: Observation) -> Action:
        m = obs.motion
        from sim.sensors.perception import Perception

        blind = Perception((), None, float("inf"))
        return self.ctrl.drive(m.x, m.y, m.heading, m.speed, blind)
