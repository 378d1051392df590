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


def build_highway(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    entry_lane: int,
    length: float,
    changes: list[int],
) -> ModuleOut:
    """Straight highway split in 3 segments; ``changes`` lists lane-change directions (-1 left,
    +1 right) performed at the segment boundaries, in order (at most 2)."""
    p = f"m{k}"
    xs = [0.0, length / 3, 2 * length / 3, length]
    nodes = [entry, f"{p}b", f"{p}c", f"{p}x"]
    for i in range(3):
        nb.highway_road(pose, nodes[i], nodes[i + 1], xs[i], xs[i + 1], 0.0, "highway")
    if k == 0:
        nb.sources.append((nodes[0], nodes[1]))
    lane = entry_lane
    legs: list[Leg] = []
    mans: list[Manoeuvre] = []
    seg_lanes = [lane]
    for c in changes[:2]:
        lane = int(np.clip(lane + c, 0, HIGHWAY_LANES - 1))
        seg_lanes.append(lane)
    while len(seg_lanes) < 3:
        seg_lanes.append(seg_lanes[-1])
    for i in range(3):
        legs.append(Leg((nodes[i], nodes[i + 1], seg_lanes[i]), 0.0, xs[i + 1] - xs[i]))
        if i > 0 and seg_lanes[i] != seg_lanes[i - 1]:
            left = seg_lanes[i] < seg_lanes[i - 1]
            side = "left" if left else "right"
            mans.append(
                Manoeuvre(
                    "lane_left" if left else "lane_right",
                    i,
                    0.0,
                    f"change to the {side} lane",
                    f"change_lane_{side}",
                )
            )
    exit_pose = pose.compose(Pose(length, 0.0, 0.0))
    return ModuleOut(legs, mans, nodes[3], exit_pose, "H", seg_lanes[2], "highway")


def build_exit(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    entry_lane: int,
    take: bool,
    compact: bool = False,
) -> ModuleOut:
    """Highway with a 100 m deceleration lane and a 90-degree right exit ramp (radius 40 m)."""
    p = f"m{k}"
    a1 = 60.0 if compact else 120.0
    a2 = a1 + (40.0 if compact else 80.0)  # end of the pre-exit section
    b = a2 + 100.0  # end of the deceleration lane: the ramp diverges here
    end = b + (40.0 if compact else 120.0)
    n = [entry, f"{p}a", f"{p}b", f"{p}c", f"{p}x"]
    nb.highway_road(pose, n[0], n[1], 0.0, a1, 0.0, "exit")
    nb.highway_road(pose, n[1], n[2], a1, a2, 0.0, "exit")
    nb.highway_road(pose, n[2], n[3], a2, b, 0.0, "exit", extra_right=True)
    nb.highway_road(pose, n[3], n[4], b, end, 0.0, "exit")
    if k == 0:
        nb.sources.append((n[0], n[1]))
    r = 40.0
    y_dec = HIGHWAY_LANES * LANE_WIDTH  # deceleration lane centre
    ramp_mid, ramp_end = f"{p}r", f"{p}u"
    nb.arc(
        pose,
        n[3],
        ramp_mid,
        (b, y_dec + r),
        r,
        -math.pi / 2,
        0.0,
        True,
        (C, C),
        "exit_ramp",
        "exit",
    )
    ramp_len = 40.0
    nb.straight(
        pose,
        ramp_mid,
        ramp_end,
        (b + r, y_dec + r),
        (b + r, y_dec + r + ramp_len),
        (C, C),
        "exit_ramp",
        "exit",
    )
    legs: list[Leg] = []
    mans: list[Manoeuvre] = []
    if take:
        # Lane changes to the rightmost lane over the first two segments, then the decel lane.
        l0 = entry_lane
        l1 = min(l0 + 1, HIGHWAY_LANES - 1)
        l2 = HIGHWAY_LANES - 1
        legs.append(Leg((n[0], n[1], l0), 0.0, a1))
        legs.append(Leg((n[1], n[2], l1), 0.0, a2 - a1))
        if l2 != l1:
            legs[-1] = Leg((n[1], n[2], l1), 0.0, (a2 - a1) / 2)
            legs.append(Leg((n[1], n[2], l2), (a2 - a1) / 2, a2 - a1))
        legs.append(Leg((n[2], n[3], HIGHWAY_LANES), 0.0, b - a2))
        legs.append(Leg((n[3], ramp_mid, 0), 0.0, r * math.pi / 2))
        legs.append(Leg((ramp_mid, ramp_end, 0), 0.0, ramp_len))
        take_leg = next(i for i, lg in enumerate(legs) if lg.lane[2] == HIGHWAY_LANES)
        mans.append(
            Manoeuvre("take_exit", take_leg, 0.0, "take the exit on the right", "take_exit")
        )
        exit_pose = pose.compose(Pose(b + r, y_dec + r + ramp_len, math.pi / 2))
        return ModuleOut(legs, mans, ramp_end, exit_pose, "U", 0, "exit")
    lane = min(entry_lane, HIGHWAY_LANES - 1)
    for i in range(4):
        legs.append(Leg((n[i], n[i + 1], lane), 0.0, [a1, a2 - a1, b - a2, end - b][i]))
    mans.append(
        Manoeuvre("pass_exit", 2, 0.0, "keep lane, do not take the exit", "keep_lane", False)
    )
    exit_pose = pose.compose(Pose(end, 0.0, 0.0))
    return ModuleOut(legs, mans, n[4], exit_pose, "H", lane, "exit")


def build_merge(
    nb: NetBuilder, k: int, pose: Pose, entry: str, length: float, compact: bool = False
) -> ModuleOut:
    """On-ramp (60 m straight, 80 m S-curve) joining a 100 m acceleration lane on the right of a
    3-lane highway that extends 120 m upstream (where its traffic comes from)."""
    p = f"m{k}"
    ramp0 = 30.0 if compact else 60.0
    s_len = 60.0 if compact else 80.0
    x1 = ramp0 + s_len  # start of the acceleration lane
    x2 = x1 + 100.0
    end = max(x2 + 40.0, length)
    y_acc = -8.0
    y0 = y_acc - HIGHWAY_LANES * LANE_WIDTH  # lane 0 of the highway
    h0, h1, h2, hx = f"{p}h0", f"{p}h1", f"{p}h2", f"{p}x"
    nb.highway_road(pose, h0, h1, -120.0, x1, y0, "merge")
    nb.highway_road(pose, h1, h2, x1, x2, y0, "merge", extra_right=True)
    nb.highway_road(pose, h2, hx, x2, end, y0, "merge")
    nb.sources.append((h0, h1))
    r1 = f"{p}r1"
    nb.straight(pose, entry, r1, (0.0, 0.0), (ramp0, 0.0), (C, C), "merge_ramp", "merge")
    nb.sine(
        pose,
        r1,
        h1,
        (ramp0, y_acc / 2),
        (x1, y_acc / 2),
        -y_acc / 2,
        math.pi / s_len,
        math.pi / 2,
        (C, C),
        "merge_ramp",
        "merge",
    )
    if k == 0:
        nb.sources.append((entry, r1))
    last = HIGHWAY_LANES - 1
    legs = [
        Leg((entry, r1, 0), 0.0, ramp0),
        Leg((r1, h1, 0), 0.0, s_len),
        Leg((h1, h2, HIGHWAY_LANES), 0.0, 40.0),
        Leg((h1, h2, last), 40.0, 100.0),
        Leg((h2, hx, last), 0.0, end - x2),
    ]
    mans = [Manoeuvre("merge", 3, 40.0, "merge left onto the highway", "change_lane_left")]
    exit_pose = pose.compose(Pose(end, y0, 0.0))
    return ModuleOut(legs, mans, hx, exit_pose, "H", last, "merge")


# ---------------------------------------------------------------------------- urban modules

ARM_ORDER = ("W", "S", "E", "N")
"""Arms in circulation order (right-hand traffic); the ego always enters from W."""
ARM_ANGLE = {"W": math.pi, "S": math.pi / 2, "E": 0.0, "N": -math.pi / 2}
"""Direction from the junction centre out along each arm, in the module's centre frame."""


def _arm_pose(center_pose: Pose, arm: str) -> Pose:
    """A frame whose geometry, written for the W arm, lands on ``arm`` (rotation about centre)."""
    return center_pose.compose(Pose(0.0, 0.0, ARM_ANGLE[arm] - math.pi))


def build_roundabout(
    nb: NetBuilder, k: int, pose: Pose, entry: str, exit_n: int, compact: bool = False
) -> ModuleOut:
    """Single-lane roundabout (centre-line radius 20 m) with entry and exit fillets (radius 10 m)
    tangent to the arms and the ring. The ego enters from W and takes exit ``exit_n`` (1..3)."""
    if exit_n not in (1, 2, 3):
        raise ValueError("roundabout exit must be 1, 2 or 3")
    p = f"m{k}"
    R, r, arm_len = 20.0, 10.0, (50.0 if compact else 75.0)
    off = LANE_WIDTH / 2
    fx = -math.sqrt((R + r) ** 2 - (off + r) ** 2)
    center_pose = pose.compose(Pose(arm_len, -off, 0.0))
    # Phases on the ring (centre frame, W arm): entry merges at phi_e, exit leaves at phi_x.
    phi_e = math.atan2(off + r, fx)  # in (pi/2, pi)
    phi_x = math.atan2(-(off + r), fx) + 2 * math.pi  # in (pi, 3pi/2), unwrapped above phi_e
    in_start = {a: f"{p}{a}i" for a in ARM_ORDER}
    in_start["W"] = entry
    names = {a: (f"{p}{a}f", f"{p}{a}e", f"{p}{a}x", f"{p}{a}g", f"{p}{a}o") for a in ARM_ORDER}
    # names: (fillet start on arm, entry point on ring, exit point on ring, arm after exit, arm end)
    ring_lines = (C, N)
    for a in ARM_ORDER:
        ap = _arm_pose(center_pose, a)
        f0, e_ring, x_ring, g, o = names[a]
        nb.straight(ap, in_start[a], f0, (-arm_len, off), (fx, off), (S, C), "urban", "roundabout")
        nb.arc(
            ap,
            f0,
            e_ring,
            (fx, off + r),
            r,
            -math.pi / 2,
            math.atan2(-(off + r), -fx),
            True,
            (N, C),
            "roundabout",
            "roundabout",
        )
        nb.arc(
            ap,
            x_ring,
            g,
            (fx, -(off + r)),
            r,
            math.atan2(off + r, -fx),
            math.pi / 2,
            True,
            (N, C),
            "roundabout",
            "roundabout",
        )
        nb.straight(ap, g, o, (fx, -off), (-arm_len, -off), (S, C), "urban", "roundabout")
        if a != "W":
            nb.sources.append((in_start[a], f0))
    # Ring segments, circulating with decreasing phase: entry(a) -> exit(next arm) -> entry(next).
    for i, a in enumerate(ARM_ORDER):
        nxt = ARM_ORDER[(i + 1) % 4]
        rot = ARM_ANGLE[a] - math.pi
        rot_n = ARM_ANGLE[nxt] - math.pi
        ph_e = phi_e + rot
        ph_xn = phi_x + rot_n
        while ph_xn >= ph_e:
            ph_xn -= 2 * math.pi
        cp = center_pose
        nb.arc(
            cp,
            names[a][1],
            names[nxt][2],
            (0, 0),
            R,
            ph_e,
            ph_xn,
            False,
            ring_lines,
            "roundabout",
            "roundabout",
        )
        ph_en = phi_e + rot_n
        while ph_en >= ph_xn:
            ph_en -= 2 * math.pi
        nb.arc(
            cp,
            names[nxt][2],
            names[nxt][1],
            (0, 0),
            R,
            ph_xn,
            ph_en,
            False,
            ring_lines,
            "roundabout",
            "roundabout",
        )
    ring_keys = [(names[a][1], names[ARM_ORDER[(i + 1) % 4]][2]) for i, a in enumerate(ARM_ORDER)]
    ring_keys += [(names[a][2], names[a][1]) for a in ARM_ORDER]
    for i, a in enumerate(ARM_ORDER):
        prev = ARM_ORDER[(i - 1) % 4]
        nxt = ARM_ORDER[(i + 1) % 4]
        fillet = nb.net.get_lane((names[a][0], names[a][1], 0))
        nb.yields.append(
            YieldPoint(
                entry=(names[a][0], names[a][1]),
                circle_upstream=[(names[prev][1], names[a][2]), (names[a][2], names[a][1])],
                merge_point=fillet.position(fillet.length, 0),
                circle_downstream=[(names[a][1], names[nxt][2])],
                ring=ring_keys,
            )
        )
    # Ego legs: W inbound, fillet, ring segments up to the chosen exit, exit fillet, out arm.
    out_arm = ARM_ORDER[exit_n]
    legs = [Leg((entry, names["W"][0], 0), 0.0, arm_len + fx)]
    legs.append(
        Leg((names["W"][0], names["W"][1], 0), 0.0, _len(nb, (names["W"][0], names["W"][1], 0)))
    )
    cur = names["W"][1]
    for j in range(1, exit_n + 1):
        arm = ARM_ORDER[j]
        legs.append(Leg((cur, names[arm][2], 0), 0.0, _len(nb, (cur, names[arm][2], 0))))
        if j < exit_n:
            legs.append(
                Leg(
                    (names[arm][2], names[arm][1], 0),
                    0.0,
                    _len(nb, (names[arm][2], names[arm][1], 0)),
                )
            )
            cur = names[arm][1]
    xr, g, o = names[out_arm][2], names[out_arm][3], names[out_arm][4]
    legs.append(Leg((xr, g, 0), 0.0, _len(nb, (xr, g, 0))))
    legs.append(Leg((g, o, 0), 0.0, _len(nb, (g, o, 0))))
    ordinal = {1: "first", 2: "second", 3: "third"}[exit_n]
    mans = [
        Manoeuvre(
            "roundabout_exit",
            1,
            0.0,
            f"at the roundabout, take the {ordinal} exit",
            f"roundabout_exit_{exit_n}",
        )
    ]
    exit_pose = _arm_pose(center_pose, out_arm).compose(Pose(-arm_len, -off, math.pi))
    return ModuleOut(legs, mans, o, exit_pose, "U", 0, "roundabout")


def _len(nb: NetBuilder, idx: LaneIndex) -> float:
    return float(nb.net.get_lane(idx).length)


def build_intersection(
    nb: NetBuilder,
    k: int,
    pose: Pose,
    entry: str,
    turn: str,
    offset_s: float,
    compact: bool = False,
) -> ModuleOut:
    """Signalised 4-way junction. Stop lines 10 m from the centre; right turns on 8 m arcs, left
    turns on 12 m arcs. The ego enters from W and turns ``left``, ``right`` or goes ``straight``.
    Lights serve one arm at a time (W, S, E, N), so no movements conflict."""
    if turn not in ("left", "right", "straight"):
        raise ValueError("turn must be left, right or straight")
    p = f"m{k}"
    b = 10.0
    arm_len = 55.0 if compact else 80.0
    off = LANE_WIDTH / 2
    center_pose = pose.compose(Pose(arm_len, -off, 0.0))
    ins = {a: f"{p}{a}i" for a in ARM_ORDER}
    ins["W"] = entry
    stop = {a: f"{p}{a}s" for a in ARM_ORDER}
    outs = {a: f"{p}{a}o" for a in ARM_ORDER}
    ends = {a: f"{p}{a}z" for a in ARM_ORDER}
    for a in ARM_ORDER:
        ap = _arm_pose(center_pose, a)
        nb.straight(
            ap, ins[a], stop[a], (-arm_len, off), (-b, off), (S, C), "urban", "intersection"
        )
        nb.straight(
            ap, outs[a], ends[a], (-b, -off), (-arm_len, -off), (S, C), "urban", "intersection"
        )
        if a != "W":
            nb.sources.append((ins[a], stop[a]))
    # Connectors through the box, written for the W approach and rotated per arm. The right
    # neighbour of an approach is the next arm in ARM_ORDER, straight is two on, left three on.
    for i, a in enumerate(ARM_ORDER):
        ap = _arm_pose(center_pose, a)
        right, straight, left = (ARM_ORDER[(i + j) % 4] for j in (1, 2, 3))
        nb.straight(
            ap, stop[a], outs[straight], (-b, off), (b, off), (N, N), "urban", "intersection"
        )
        nb.arc(
            ap,
            stop[a],
            outs[right],
            (-b, b),
            b - off,
            -math.pi / 2,
            0.0,
            True,
            (N, N),
            "turn",
            "intersection",
        )
        nb.arc(
            ap,
            stop[a],
            outs[left],
            (-b, -b),
            b + off,
            math.pi / 2,
            0.0,
            False,
            (N, N),
            "turn",
            "intersection",
        )
    nb.intersections.append(
        Intersection(
            name=f"{p}tl",
            approaches=[(ins[a], stop[a]) for a in ARM_ORDER],
            offset_s=offset_s,
            center=center_pose.apply((0.0, 0.0)),
        )
    )
    out_arm = {"right": "S", "straight": "E", "left": "N"}[turn]
    legs = [
        Leg((entry, stop["W"], 0), 0.0, arm_len - b),
        Leg((stop["W"], outs[out_arm], 0), 0.0, _len(nb, (stop["W"], outs[out_arm], 0))),
        Leg((outs[out_arm], ends[out_arm], 0), 0.0, arm_len - b),
    ]
    text = {
        "left": "turn left at the next intersection",
        "right": "turn right at the next intersection",
        "straight": "go straight at the next intersection",
    }[turn]
    mans = [
        Manoeuvre(
            f"turn_{turn}" if turn != "straight" else "straight", 1, 0.0, text, f"turn_{turn}"
        )
    ]
    exit_pose = _arm_pose(center_pose, out_arm).compose(Pose(-arm_len, -off, math.pi))
    return ModuleOut(legs, mans, ends[out_arm], exit_pose, "U", 0, "intersection")


# ---------------------------------------------------------------------------- spatial index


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
