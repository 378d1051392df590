"""The agent interface and registry."""

from __future__ import annotations

from collections.abc import Callable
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


_REGISTRY: dict[str, Callable[..., Agent]] = {}


def register(name: str) -> Callable[[Callable[..., Agent]], Callable[..., Agent]]:
    def deco(factory: Callable[..., Agent]) -> Callable[..., Agent]:
        _REGISTRY[name] = factory
        return factory

    return deco


PLUGINS: dict[str, tuple[str, str]] = {"learned": ("trainer.agent", "learned")}
"""Agents that live outside ``sim`` (which imports nothing of ours): name -> (module, factory).
A fixed table: a name typed on the command line can only select one of these, never import an
arbitrary module."""


POLICIES: dict[str, tuple[str, str]] = {"mobc": ("trainer.agent", "policy")}
"""Learned policies that drive beside a base agent (eq. 4), by name, like :data:`PLUGINS`."""


def make_policy(name: str, **kwargs: object):  # noqa: ANN201  (sim.hil.episode.LearnedPolicy)
    """A learned policy from :data:`POLICIES` (e.g. ``make_policy("mobc", path=...)``)."""
    if name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; known: {', '.join(POLICIES)}")
    import importlib

    mod, attr = POLICIES[name]
    return getattr(importlib.import_module(mod), attr)(**kwargs)


def registered_agents() -> list[str]:
    _load_builtin()
    return sorted([*_REGISTRY, *PLUGINS])


def make_agent(name: str, seed: int = 0, **kwargs: object) -> Agent:
    """Instantiate a registered agent by name (built-in, or one of :data:`PLUGINS`, such as the
    learned MOBC agent). Unknown names raise ``KeyError`` listing the known ones."""
    _load_builtin()
    if name in PLUGINS:
        import importlib

        mod, attr = PLUGINS[name]
        return getattr(importlib.import_module(mod), attr)(seed=seed, **kwargs)
    if name not in _REGISTRY:
        raise KeyError(f"unknown agent {name!r}; known agents: {', '.join(registered_agents())}")
    return _REGISTRY[name](seed=seed, **kwargs)


def _load_builtin() -> None:
    # Imported lazily so that importing sim.agents does no work.
    from sim.agents import base_agents, expert  # noqa: F401
