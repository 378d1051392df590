"""Which vehicles are on a lane, for one frozen set of positions: the neighbour search's index.

highway-env's IDM and MOBIL ask the road, for every vehicle and for every lane it might change
to, which vehicle is ahead and behind. Its answer tests every other vehicle against every lane
it searches (``local_coordinates`` then ``on_lane`` with a 1 m margin), which is most of a world
step. While the road *acts*, no vehicle moves, so those answers are fixed: :class:`Occupancy`
computes, once per lane and step, which vehicles are on the lane and where, and only for the
vehicles inside the lane's bounding box (a box that holds every position ``on_lane`` accepts).
The neighbour search then reads the few vehicles per lane, with the same answers as the scan.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane

ON_LANE_MARGIN = 1.0
"""The margin of highway-env's neighbour search (``on_lane(..., margin=1)``) [m]."""


def lane_box(lane: AbstractLane) -> tuple[float, float, float, float] | None:
    """(x_min, y_min, x_max, y_max) holding every position that is on ``lane`` with the search's
    margin, or None for a lane type whose geometry this does not know (then no prefilter).

    On a straight, circular or sine lane, a position on the lane lies within ``width / 2 +
    margin`` of the centre line's point at the same longitudinal coordinate, which is within
    ``[-VEHICLE_LENGTH, length + VEHICLE_LENGTH)``; the centre line is sampled at most 1 m apart
    along that span, and the box is padded by the lateral bound, the largest gap between samples
    and 1 m more."""
    if not isinstance(lane, StraightLane | CircularLane | SineLane):
        return None
    ext = lane.VEHICLE_LENGTH + 1.0
    n = max(2, int(math.ceil(lane.length + 2 * ext)) + 1)
    pts = np.array([lane.position(s, 0.0) for s in np.linspace(-ext, lane.length + ext, n)])
    gap = float(np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
    width = max(lane.width_at(0.0), lane.width_at(lane.length))
    pad = width / 2 + ON_LANE_MARGIN + gap + 1.0
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


class Occupancy:
    """Per-lane lists of ``(index, vehicle, longitudinal)`` for the vehicles on each lane, valid
    while :meth:`freeze` holds (the road acting: positions and the vehicle list fixed)."""

    def __init__(self) -> None:
        self._boxes: dict[int, tuple[float, float, float, float] | None] = {}
        self._on: dict[int, list[tuple[int, object, float]]] = {}
        self._vehicles: list | None = None
        self._pos: np.ndarray | None = None

    @property
    def frozen(self) -> bool:
        return self._vehicles is not None

    def freeze(self, vehicles: list) -> None:
        self._vehicles, self._pos = vehicles, None
        self._on.clear()

    def thaw(self) -> None:
        self._vehicles, self._pos = None, None
        self._on.clear()

    def on(self, lane: AbstractLane) -> list[tuple[int, object, float]]:
        """The vehicles on ``lane`` (``on_lane`` with the 1 m margin), in the road's order."""
        got = self._on.get(id(lane))
        if got is not None:
            return got
        vehicles = self._vehicles
        assert vehicles is not None, "Occupancy.on outside freeze()"
        key = id(lane)
        if key not in self._boxes:
            self._boxes[key] = lane_box(lane)
        box = self._boxes[key]
        if box is None:
            idx = range(len(vehicles))
        else:
            if self._pos is None:
                self._pos = np.array([v.position for v in vehicles], dtype=float).reshape(-1, 2)
            p = self._pos
            inside = (
                (p[:, 0] >= box[0])
                & (p[:, 0] <= box[2])
                & (p[:, 1] >= box[1])
                & (p[:, 1] <= box[3])
            )
            idx = np.flatnonzero(inside).tolist()
        got = []
        for i in idx:
            v = vehicles[i]
            s_v, lat_v = lane.local_coordinates(v.position)
            if lane.on_lane(v.position, s_v, lat_v, margin=ON_LANE_MARGIN):
                got.append((i, v, s_v))
        self._on[key] = got
        return got
