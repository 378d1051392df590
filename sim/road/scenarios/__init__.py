"""One builder per scenario module (the route composer, :mod:`sim.road.routes`, calls them)."""

from __future__ import annotations

from sim.road.scenarios.exit import build_exit
from sim.road.scenarios.highway import build_highway
from sim.road.scenarios.intersection import build_intersection
from sim.road.scenarios.merge import build_merge
from sim.road.scenarios.roundabout import build_roundabout

__all__ = ["build_exit", "build_highway", "build_intersection", "build_merge", "build_roundabout"]
