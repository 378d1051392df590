"""Headless episodes: drive one route with one agent and score it.

Pure computation, no I/O and no sleeping, so the same loop can serve evaluation, data
collection and (paced by the server) live supervision.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from sim.agents.base import Agent, make_agent
from sim.routes import BuiltRoute, get_route
from sim.world import Observation, World, WorldConfig, observe


@dataclass(frozen=True)
class EpisodeResult:
    """The scored outcome of one route."""

    route: str
    agent: str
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

    def to_json(self) -> dict:
        d = asdict(self)
        d["is"] = d.pop("is_")
        return d


def run_route(
    route: BuiltRoute | str,
    agent: Agent | str,
    seed: int = 0,
    config: WorldConfig | None = None,
    on_step: Callable[[World, Observation], None] | None = None,
    max_steps: int | None = None,
) -> EpisodeResult:
    """Drive ``route`` with ``agent`` until the route ends; ``on_step`` sees every step."""
    built = get_route(route) if isinstance(route, str) else route
    ag = make_agent(agent, seed=seed) if isinstance(agent, str) else agent
    world = World(built, seed=seed, config=config)
    ag.reset(built)
    t0 = time.perf_counter()
    steps = 0
    while not world.done and (max_steps is None or steps < max_steps):
        obs = observe(world, cameras=ag.needs_cameras, privileged=ag.privileged)
        if on_step is not None:
            on_step(world, obs)
        world.step(ag.act(obs))
        steps += 1
    sc = world.score
    return EpisodeResult(
        route=built.id,
        agent=ag.name,
        seed=seed,
        ds=round(sc.ds, 3),
        rc=round(sc.rc, 3),
        is_=round(sc.infraction_score, 4),
        completed=sc.completed,
        failure=sc.failure,
        infractions=sc.to_dict()["infractions"],
        steps=steps,
        duration_s=round(world.time, 3),
        wall_s=round(time.perf_counter() - t0, 3),
    )
