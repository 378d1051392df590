"""Shared helpers for sim tests: route lookup by scenario and placing the ego."""

from __future__ import annotations

from sim.road.routes import BuiltRoute, get_route, suite_ids
from sim.world.core import World, WorldConfig

EMPTY = WorldConfig(density_scale=0.0)
"""A world with no background traffic (scripted scenes)."""


def route_of(kind: str, groups: tuple[str, ...] = ("tiny",), **params: object) -> BuiltRoute:
    """The first route of ``groups`` whose first module is ``kind`` (with matching params)."""
    for rid in suite_ids(0, groups):
        r = get_route(rid)
        m = r.spec.modules[0]
        if m.kind == kind and all(m.get(k) == v for k, v in params.items()):
            return r
    raise AssertionError(f"no {kind} route in {groups} with {params}")


def place_ego(w: World, lane_index: tuple[str, str, int], lon: float, speed: float = 0.0) -> None:
    """Teleport the ego to ``lon`` on a lane, aligned with it."""
    lane = w.road.network.get_lane(lane_index)
    w.ego.position = lane.position(lon, 0.0)
    w.ego.heading = lane.heading_at(lon)
    w.ego.speed = speed
    w.ego.lane_index, w.ego.lane = lane_index, lane
    w._s = w.route.plan.locate(w.ego.position)[0]
