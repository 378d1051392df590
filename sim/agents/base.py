"""The agent interface and the agent registry.

One registry for every agent: the built-ins defined in ``sim`` (:func:`register`) and the
entry points of the ``hilobc.agents`` group (``importlib.metadata``), where the learned MOBC
agent of ``trainer`` and third-party plugins register. A name typed on the command line only
selects an entry of the registry; no module is ever imported from it. Learned policies that
drive beside a base agent (eq. 4) register the same way, in ``hilobc.policies``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from sim.road.routes import BuiltRoute
from sim.world.control import Action
from sim.world.core import Observation


class Agent(Protocol):
    """A driving policy. ``privileged`` agents receive the world in ``observation.privileged``;
    ``needs_cameras`` agents receive rendered camera views."""

    name: str
    privileged: bool
    needs_cameras: bool

    def reset(self, route: BuiltRoute) -> None: ...

    def act(self, observation: Observation) -> Action: ...


ENTRY_POINTS = "hilobc.agents"
"""The entry-point group agents register in: built-in and third-party alike."""
POLICY_ENTRY_POINTS = "hilobc.policies"
"""The entry-point group of learned policies that drive beside a base agent (eq. 4)."""
BUILTIN_DIST = "hilobc-lab"

_BUILTIN: dict[str, Callable[..., Agent]] = {}
"""The agents defined in ``sim`` (the :func:`register` decorator). The learned MOBC agent
lives in ``trainer``, which ``sim`` never imports: it is an entry point of this package, found
like any plugin."""


def register(name: str) -> Callable[[Callable[..., Agent]], Callable[..., Agent]]:
    def deco(factory: Callable[..., Agent]) -> Callable[..., Agent]:
        _BUILTIN[name] = factory
        return factory

    return deco


@dataclass(frozen=True)
class AgentEntry:
    """One agent of the registry."""

    name: str
    """What ``--agent`` takes."""
    source: str
    """``builtin``, or the distribution that registered it (``hilobc-lab`` for the learned
    agent, a plugin package's name otherwise)."""
    target: str
    """Where its factory lives (``module:attribute``), loaded only when the agent is used."""


def _entry_points(group: str) -> list:
    from importlib.metadata import entry_points

    return sorted(entry_points(group=group), key=lambda ep: ep.name)


def agent_entries() -> dict[str, AgentEntry]:
    """Every agent: the built-ins, then the ``hilobc.agents`` entry points of installed
    packages. A plugin cannot replace a built-in (its entry is skipped)."""
    _load_builtin()
    out = {n: AgentEntry(n, "builtin", f"{f.__module__}:{getattr(f, '__qualname__', n)}")
           for n, f in _BUILTIN.items()}  # fmt: skip
    for ep in _entry_points(ENTRY_POINTS):
        if ep.name in out:
            continue
        dist = getattr(ep.dist, "name", None) or "?"
        out[ep.name] = AgentEntry(ep.name, dist, ep.value)
    return out


def registered_agents() -> list[str]:
    return sorted(agent_entries())


NOT_BASE = ("learned", "expert")
"""Registered agents that are not base policies: MOBC alone, and the privileged expert (the
supervisor's manual control)."""


def base_policies() -> list[str]:
    """The registered agents a car can drive under, with MOBC beside it (plugins included)."""
    return [a for a in registered_agents() if a not in NOT_BASE]


def _factory(name: str) -> Callable[..., Agent]:
    _load_builtin()
    if name in _BUILTIN:
        return _BUILTIN[name]
    for ep in _entry_points(ENTRY_POINTS):
        if ep.name == name:
            return ep.load()  # a registered entry point, never a typed module name
    raise KeyError(f"unknown agent {name!r}; known agents: {', '.join(registered_agents())}")


def describe_agent(name: str) -> str:
    """The agent's one-line description: its factory's ``description`` or docstring."""
    f = _factory(name)
    text = getattr(f, "description", None) or (f.__doc__ or "").strip()
    return text.splitlines()[0].strip() if text else ""


def make_agent(name: str, seed: int = 0, **kwargs: object) -> Agent:
    """Instantiate a registered agent by name (built-in, or an entry point of the
    ``hilobc.agents`` group, such as the learned MOBC agent). Unknown names raise
    ``KeyError`` listing the known ones."""
    return _factory(name)(seed=seed, **kwargs)


def make_policy(name: str, **kwargs: object):  # (sim.hil.episode.LearnedPolicy)
    """A learned policy of the ``hilobc.policies`` entry points (``make_policy("mobc",
    path=...)``)."""
    for ep in _entry_points(POLICY_ENTRY_POINTS):
        if ep.name == name:
            return ep.load()(**kwargs)
    known = ", ".join(ep.name for ep in _entry_points(POLICY_ENTRY_POINTS)) or "none installed"
    raise KeyError(f"unknown policy {name!r}; known: {known}")


class FunctionAgent:
    """An agent around any ``act(observation) -> (steer, throttle, brake)`` callable (a plugin's
    quickest form: README, "Agent plugins"). ``observation`` is
    :class:`sim.world.core.Observation`; the result may be an :class:`Action` or a 3-sequence."""

    privileged = False

    def __init__(self, name: str, act: Callable[[Observation], object],
                 needs_cameras: bool = False, reset: Callable[[BuiltRoute], None] | None = None,
                 ) -> None:  # fmt: skip
        self.name, self._act, self._reset = name, act, reset
        self.needs_cameras = needs_cameras

    def reset(self, route: BuiltRoute) -> None:
        if self._reset is not None:
            self._reset(route)

    def act(self, observation: Observation) -> Action:
        a = self._act(observation)
        if isinstance(a, Action):
            return a
        steer, throttle, brake = (float(x) for x in a)  # type: ignore[union-attr]
        return Action.clipped(steer, throttle, brake)


def _load_builtin() -> None:
    # Imported lazily so that importing sim.agents does no work.
    from sim.agents import base_agents, expert  # noqa: F401
