"""Road networks for the five scenario types, built on highway-env's lane and RoadNetwork API.

Every scenario is a *module* laid out in its own local frame (entry at the origin, heading +x) and
placed in the world by a :class:`Pose`. Modules chain into one network per route: a module's exit
node is the next module's entry node. Two link types join modules:

* ``H``: a 3-lane one-way highway; the pose is the centre of lane 0 (the leftmost), lanes
  1 and 2 lie 4 m and 8 m to its right (+y in the local frame).
* ``U``: a single urban lane; the pose is the centre of the ego's lane.

Modules (link in -> link out):

* ``highway``      H -> H   straight 3-lane highway, optional lane changes;
* ``exit``         H -> U   highway with a deceleration lane and a right exit ramp (or H -> H when
                            the route passes the exit);
* ``merge``        U -> H   an on-ramp merging from the right into a 3-lane highway;
* ``roundabout``   U -> U   single-lane roundabout, radius 20 m, four two-way arms;
* ``intersection`` U -> U   signalised 4-way junction, one lane each way, protected phases.

Frames follow highway-env: x forward, y to the right of the road direction, heading measured
from +x toward +y (so a right turn increases heading, and circular lanes with
``clockwise=False`` turn left). Right-hand traffic: roundabouts circulate with the island on the
driver's left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

LaneIndex = tuple[str, str, int]
RoadKey = tuple[str, str]

LANE_WIDTH = 4.0
"""Lane width [m] (highway-env's default)."""
HIGHWAY_LANES = 3

C, S, N = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE

SPEED = {
    "highway": 25.0,
    "exit_ramp": 14.0,
    "merge_ramp": 16.0,
    "urban": 12.5,
    "roundabout": 8.0,
    "turn": 7.0,
}
"""Speed limits per road kind [m/s]."""


@dataclass(frozen=True)
class Pose:
    """A 2-D rigid transform: a point and a heading [m, m, rad]."""

    x: float
    y: float
    heading: float

    def apply(self, p: tuple[float, float] | np.ndarray) -> np.ndarray:
        """Map a local point to the world."""
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([self.x + c * p[0] - s * p[1], self.y + s * p[0] + c * p[1]])

    def compose(self, local: Pose) -> Pose:
        """The pose of ``local`` (expressed in this frame) in the world."""
        p = self.apply((local.x, local.y))
        return Pose(float(p[0]), float(p[1]), self.heading + local.heading)


@dataclass(frozen=True)
class Leg:
    """One piece of the ego's planned lane sequence: ``lane`` from ``lon0`` to ``lon1`` [m]."""

    lane: LaneIndex
    lon0: float
    lon1: float


@dataclass(frozen=True)
class Manoeuvre:
    """A planned manoeuvre, located at longitudinal ``lon`` on ``legs[leg]`` of its route."""

    kind: str
    """lane_left | lane_right | take_exit | merge | roundabout_exit | turn_left | turn_right |
    straight | pass_exit (the last is an instruction, not a manoeuvre)."""
    leg: int
    lon: float
    text: str
    """The language instruction issued before it."""
    command: str
    """The high-level command that executes it (see the agents issue)."""
    counts: bool = True
    """Whether it counts as a manoeuvre for the route-shape rules."""


@dataclass
class Intersection:
    """A signalised junction: one approach road per arm, served in turn (protected phases)."""

    name: str
    approaches: list[RoadKey]
    """Inbound roads, in phase order; each ends at its stop line."""
    offset_s: float
    """Phase offset [s], seeded per route."""
    center: np.ndarray
    green_s: float = 7.0
    yellow_s: float = 2.0
    all_red_s: float = 1.0

    @property
    def cycle_s(self) -> float:
        return len(self.approaches) * (self.green_s + self.yellow_s + self.all_red_s)

    def state(self, road: RoadKey, t: float) -> str:
        """'green' | 'yellow' | 'red' for an approach at time ``t`` [s]."""
        k = self.approaches.index(road)
        slot = self.green_s + self.yellow_s + self.all_red_s
        tt = (t + self.offset_s) % self.cycle_s - k * slot
        if 0 <= tt < self.green_s:
            return "green"
        if self.green_s <= tt < self.green_s + self.yellow_s:
            return "yellow"
        return "red"


@dataclass
class YieldPoint:
    """A roundabout entry: traffic on ``circle_upstream`` has priority over ``entry``."""

    entry: RoadKey
    circle_upstream: list[RoadKey]
    merge_point: np.ndarray
    circle_downstream: list[RoadKey] = field(default_factory=list)
    ring: list[RoadKey] = field(default_factory=list)
    """Every ring segment of the roundabout (for its capacity check)."""


@dataclass
class ModuleOut:
    """What a module builder returns to the route composer."""

    legs: list[Leg]
    manoeuvres: list[Manoeuvre]
    exit_node: str
    exit_pose: Pose
    exit_link: str
    exit_lane: int
    scenario: str


@dataclass
class NetBuilder:
    """Accumulates lanes (placed by poses) and junction metadata for one route's network."""

    net: RoadNetwork = field(default_factory=RoadNetwork)
    road_kind: dict[RoadKey, str] = field(default_factory=dict)
    road_scenario: dict[RoadKey, str] = field(default_factory=dict)
    intersections: list[Intersection] = field(default_factory=list)
    yields: list[YieldPoint] = field(default_factory=list)
    sources: list[RoadKey] = field(default_factory=list)
    """Roads where background traffic enters the network (no predecessor)."""

    def _add(self, a: str, b: str, lane: AbstractLane, kind: str, scenario: str) -> None:
        lane.speed_limit = SPEED[kind]
        self.net.add_lane(a, b, lane)
        self.road_kind[(a, b)] = kind
        self.road_scenario[(a, b)] = scenario

    def straight(
        self,
        pose: Pose,
        a: str,
        b: str,
        p0: tuple[float, float],
        p1: tuple[float, float],
        lines: tuple,
        kind: str,
        scenario: str,
    ) -> None:
        self._add(
            a, b, StraightLane(pose.apply(p0), pose.apply(p1), line_types=lines), kind, scenario
        )

    def arc(
        self,
        pose: Pose,
        a: str,
        b: str,
        center: tuple[float, float],
        radius: float,
        ph0: float,
        ph1: float,
        clockwise: bool,
        lines: tuple,
        kind: str,
        scenario: str,
    ) -> None:
        lane = CircularLane(
            pose.apply(center),
            radius,
            ph0 + pose.heading,
            ph1 + pose.heading,
            clockwise=clockwise,
            line_types=lines,
        )
        self._add(a, b, lane, kind, scenario)

    def sine(
        self,
        pose: Pose,
        a: str,
        b: str,
        p0: tuple[float, float],
        p1: tuple[float, float],
        amplitude: float,
        pulsation: float,
        phase: float,
        lines: tuple,
        kind: str,
        scenario: str,
    ) -> None:
        lane = SineLane(
            pose.apply(p0), pose.apply(p1), amplitude, pulsation, phase, line_types=lines
        )
        self._add(a, b, lane, kind, scenario)

    def highway_road(
        self,
        pose: Pose,
        a: str,
        b: str,
        x0: float,
        x1: float,
        y0: float,
        scenario: str,
        extra_right: bool = False,
    ) -> None:
        """3 highway lanes (lane 0 at local y0), plus an optional 4th auxiliary lane on the right."""
        n = HIGHWAY_LANES + (1 if extra_right else 0)
        for i in range(n):
            left = C if i == 0 else N
            right = C if i == n - 1 else S
            y = y0 + i * LANE_WIDTH
            self.straight(pose, a, b, (x0, y), (x1, y), (left, right), "highway", scenario)


# ---------------------------------------------------------------------------- highway modules


ARM_ORDER = ("W", "S", "E", "N")
"""Arms in circulation order (right-hand traffic); the ego always enters from W."""
ARM_ANGLE = {"W": math.pi, "S": math.pi / 2, "E": 0.0, "N": -math.pi / 2}
"""Direction from the junction centre out along each arm, in the module's centre frame."""


def arm_pose(center_pose: Pose, arm: str) -> Pose:
    """A frame whose geometry, written for the W arm, lands on ``arm`` (rotation about centre)."""
    return center_pose.compose(Pose(0.0, 0.0, ARM_ANGLE[arm] - math.pi))


def lane_length(nb: NetBuilder, idx: LaneIndex) -> float:
    return float(nb.net.get_lane(idx).length)


class LaneGrid:
    """A uniform grid over the network: each cell lists the lanes passing within ``cell`` of it.

    highway-env finds a vehicle's lane by scanning every lane of the network; our route networks
    hold 50-150 lanes, so that scan would dominate the step. The grid makes it local.
    """

    def __init__(self, net: RoadNetwork, cell: float = 8.0) -> None:
        self.net = net
        self.cell = cell
        self.lanes: list[tuple[LaneIndex, AbstractLane]] = []
        cells: dict[tuple[int, int], set[int]] = {}
        for a, tos in net.graph.items():
            for b, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    li = len(self.lanes)
                    self.lanes.append(((a, b, i), lane))
                    for s in np.arange(0.0, lane.length + 1e-6, cell / 2):
                        x, y = lane.position(float(s), 0.0)
                        cx, cy = int(math.floor(x / cell)), int(math.floor(y / cell))
                        for dx in (-1, 0, 1):
                            for dy in (-1, 0, 1):
                                cells.setdefault((cx + dx, cy + dy), set()).add(li)
        self.cells = {c: tuple(sorted(v)) for c, v in cells.items()}

    def candidates(self, position: np.ndarray) -> tuple[int, ...]:
        c = (int(math.floor(position[0] / self.cell)), int(math.floor(position[1] / self.cell)))
        return self.cells.get(c, ())

    def closest(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        """Same contract as ``RoadNetwork.get_closest_lane_index``, searching nearby lanes only."""
        cand = self.candidates(position)
        if not cand:
            return self.net.get_closest_lane_index(position, heading)
        best, best_d = None, math.inf
        for li in cand:
            idx, lane = self.lanes[li]
            d = lane.distance_with_heading(position, heading)
            if d < best_d:
                best, best_d = idx, d
        return best  # type: ignore[return-value]

    def lane_status(self, position: np.ndarray, heading: float) -> tuple[bool, bool, float]:
        """``(on_road, wrong_way, outside)``: whether ``position`` lies on a lane whose direction
        agrees with ``heading`` (within 90 degrees), whether it lies only on opposing lanes,
        and its distance beyond the nearest lane edge [m] (0 when on some lane)."""
        outside = math.inf
        opposing = False
        for li in self.candidates(position):
            _, lane = self.lanes[li]
            lon, lat = lane.local_coordinates(position)
            if -1.0 <= lon <= lane.length + 1.0:
                o = abs(lat) - lane.width_at(lon) / 2
                if o <= 0.0:
                    dh = abs((lane.heading_at(lon) - heading + math.pi) % (2 * math.pi) - math.pi)
                    if dh < math.pi / 2:
                        return True, False, 0.0
                    opposing = True
                outside = min(outside, max(o, 0.0))
        if opposing:
            return False, True, 0.0
        return False, False, outside
