"""Simulated perception: what a base agent's sensor stack reports, instead of simulator state.

Base agents are not privileged: they see the cameras, their motion state, the instruction, the
route map (lane graph) and this perception output, the kind a detector and a traffic-light
classifier would produce from the three cameras:

* objects within :data:`RANGE` metres: position and velocity in the world frame, with Gaussian
  position noise (sigma :data:`POS_NOISE` m) and speed noise (sigma :data:`SPEED_NOISE` m/s);
* the state of the traffic light governing the ego's lane (on the current lane or the next
  ones along the default continuation) within :data:`LIGHT_RANGE` metres, and its distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RANGE = 80.0
LIGHT_RANGE = 70.0
POS_NOISE = 0.15
SPEED_NOISE = 0.2


@dataclass(frozen=True)
class DetectedObject:
    x: float
    """World position [m]."""
    y: float
    heading: float
    """[rad]"""
    speed: float
    """[m/s]"""


@dataclass(frozen=True)
class Perception:
    objects: tuple[DetectedObject, ...]
    light_state: str | None
    """'red' | 'yellow' | 'green' | None when no light is in range."""
    light_distance: float
    """Distance to that light's stop line along the lane [m] (inf when none)."""

    def positions(self) -> np.ndarray:
        if not self.objects:
            return np.zeros((0, 2))
        return np.array([(o.x, o.y) for o in self.objects])


def perceive(world, rng: np.random.Generator) -> Perception:
    """Detections for the ego of ``world`` (noise drawn from ``rng``)."""
    ego = world.ego
    objs = []
    for v in world.road.vehicles:
        if v is ego:
            continue
        d = v.position - ego.position
        if d @ d > RANGE * RANGE:
            continue
        nx, ny, ns = rng.normal(0.0, (POS_NOISE, POS_NOISE, SPEED_NOISE))
        objs.append(
            DetectedObject(
                float(v.position[0] + nx),
                float(v.position[1] + ny),
                float(v.heading),
                max(0.0, float(v.speed + ns)),
            )
        )
    state, dist = None, math.inf
    net = world.road.network
    idx = ego.lane_index
    lane = net.get_lane(idx)
    along = lane.length - lane.local_coordinates(ego.position)[0]
    for _ in range(4):
        if idx[:2] in world.road.light_of and along > -2.0:
            state, dist = world.road.light_state(idx[:2]), float(along)
            break
        if along > LIGHT_RANGE:
            break
        nxt = net.next_lane(idx, position=ego.position)
        if nxt == idx:
            break
        idx = nxt
        along += net.get_lane(idx).length
    if dist > LIGHT_RANGE:
        state, dist = None, math.inf
    return Perception(tuple(objs), state, dist)
