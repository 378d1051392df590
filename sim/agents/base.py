"""The agent interface and registry."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from sim.control import Action
from sim.routes import BuiltRoute
from sim.world import Observation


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


def registered_agents() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def make_agent(name: str, seed: int = 0, **kwargs: object) -> Agent:
    """Instantiate a registered agent, or a plugin given as ``"package.module:factory"`` (how
    the learned MOBC agent, which lives outside ``sim``, is reached without ``sim`` importing
    it). Unknown names raise ``KeyError`` listing the known ones."""
    if ":" in name:
        import importlib

        mod, attr = name.split(":", 1)
        try:
            factory = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError) as e:
            raise KeyError(f"cannot load agent plugin {name!r}: {e}") from None
        return factory(seed=seed, **kwargs)
    _load_builtin()
    if name not in _REGISTRY:
        raise KeyError(f"unknown agent {name!r}; known agents: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](seed=seed, **kwargs)


def _load_builtin() -> None:
    # Imported lazily so that importing sim.agents does no work.
    from sim.agents import base_agents, expert  # noqa: F401
