"""The route plan: the desired path, the desired speed profile and the geometric quantities the
takeover trigger needs.

The desired path is the ego's planned lane sequence (a list of :class:`sim.road.network.Leg`) sampled
every ``ds`` metres along lane centre lines. A lane change between consecutive legs is a smooth
lateral blend (smoothstep) over ``blend`` metres, placed on the roads where both lanes exist.

Quantities (all SI units):

* ``s``: arc length along the desired path [m], the route-relative position;
* ``lateral``: signed distance of a point from the path, positive to the right [m];
* desired speed ``v*(s)`` [m/s]: the lane speed limit, capped so that lateral acceleration on
  curves stays below :data:`A_LAT_MAX`, and smoothed backwards so the ego can brake into
  curves at :data:`B_PLAN` (it ignores traffic and lights; the world adds those);
* **clearance** of a trajectory [m] (:func:`min_clearance`): over a 4 s horizon, the smallest
  bumper-to-bumper gap between the ego moving along the trajectory and any vehicle (predicted
  at constant velocity) that overlaps the ego's width in the ego's frame at that moment. Two
  trajectories are compared (the takeover trigger's obstacle term, eq. 3):

  - the **desired trajectory** (:func:`desired_trajectory`) follows the planned path with the
    plan's speed profile *and* stops for traffic and lights: IDM toward the desired speed,
    behind the nearest vehicle on the path, with a standstill gap of :data:`DESIRED_GAP`. It
    keeps its clearance;
  - the **current trajectory** (:func:`current_trajectory`) continues the present motion:
    constant yaw rate, constant speed or, when braking, constant deceleration to a stop.
    Heading into a stopped car, its clearance falls to zero while the desired one stays at the
    standstill gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.road import RoadNetwork

from sim.road.network import LaneIndex, Leg
from sim.vocab import TARGET_DISTANCES

A_LAT_MAX = 2.5
"""Comfortable lateral acceleration for the speed profile [m/s^2]."""
B_PLAN = 2.0
"""Deceleration the profile plans with before curves [m/s^2]."""
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 2.0


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


@dataclass(frozen=True)
class PathPoint:
    """A point of the desired path."""

    x: float
    y: float
    heading: float
    """Path direction [rad], highway-env convention."""
    speed: float
    """Desired speed v*(s) [m/s]."""


class RoutePlan:
    """The desired path of one route, with projection and look-ahead queries."""

    def __init__(
        self,
        net: RoadNetwork,
        legs: list[Leg],
        ds: float = 1.0,
        blend: float = 50.0,
    ) -> None:
        if not legs:
            raise ValueError("a route plan needs at least one leg")
        self.legs = legs
        self.ds = ds
        pts: list[np.ndarray] = []
        leg_of: list[int] = []
        lon_of: list[float] = []
        for i, leg in enumerate(legs):
            lane = net.get_lane(leg.lane)
            last = i == len(legs) - 1
            n = max(1, int(math.ceil((leg.lon1 - leg.lon0) / ds - 1e-9)))
            lons = leg.lon0 + (leg.lon1 - leg.lon0) * np.arange(n + (1 if last else 0)) / n
            for lon in lons:
                pts.append(lane.position(float(lon), 0.0))
                leg_of.append(i)
                lon_of.append(float(lon))
        P = np.array(pts, dtype=np.float64)
        leg_arr = np.array(leg_of)
        lon_arr = np.array(lon_of)
        # Lane-change blends, as a lateral displacement toward the target lane's centre line. A
        # leg boundary is a lane change when the lanes do not join end to start.
        self.lane_changes: list[tuple[int, LaneIndex, LaneIndex]] = []
        for i in range(len(legs) - 1):
            a, b = legs[i].lane, legs[i + 1].lane
            end_a = net.get_lane(a).position(legs[i].lon1, 0.0)
            start_b = net.get_lane(b).position(legs[i + 1].lon0, 0.0)
            if np.linalg.norm(end_a - start_b) < 1.0:
                continue
            self.lane_changes.append((i + 1, a, b))
            s_b = int(np.argmax(leg_arr == i + 1))  # first sample of leg i+1
            prev_ok = _has_lane(net, a[:2], b[2])
            next_ok = _has_lane(net, b[:2], a[2])
            half = int(blend / ds / 2)
            lo, hi = s_b - half, s_b + half
            if not prev_ok:
                lo, hi = s_b, s_b + 2 * half
            elif not next_ok:
                lo, hi = s_b - 2 * half, s_b
            lo, hi = max(lo, 0), min(hi, len(P) - 1)
            w = _smoothstep((np.arange(lo, hi) - lo) / max(hi - lo, 1))
            for j, wj in zip(range(lo, hi), w, strict=True):
                road = legs[leg_arr[j]].lane[:2]
                pa = net.get_lane((*road, a[2])).position(lon_arr[j], 0.0)
                pb = net.get_lane((*road, b[2])).position(lon_arr[j], 0.0)
                P[j] = (1 - wj) * pa + wj * pb
        # Drop duplicate points (lane junctions) so headings are well defined.
        keep = np.ones(len(P), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-3
        P, leg_arr = P[keep], leg_arr[keep]
        seg = np.diff(P, axis=0)
        seglen = np.linalg.norm(seg, axis=1)
        self.points = P
        self.s = np.concatenate([[0.0], np.cumsum(seglen)])
        self.length = float(self.s[-1])
        hd = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.concatenate([hd, hd[-1:]])
        self.leg_index = leg_arr
        # Curvature and speed profile.
        dh = np.angle(np.exp(1j * np.diff(self.heading)))
        kappa = np.zeros(len(P))
        kappa[1:] = np.abs(dh) / np.maximum(seglen, 1e-6)
        kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
        limits = np.array([net.get_lane(legs[i].lane).speed_limit for i in leg_arr])
        v = np.minimum(limits, np.sqrt(A_LAT_MAX / np.maximum(kappa, 1e-6)))
        for j in range(len(v) - 2, -1, -1):
            v[j] = min(v[j], math.sqrt(v[j + 1] ** 2 + 2 * B_PLAN * seglen[j]))
        self.speed = v
        self.curvature = kappa
        self.leg_s0 = np.array(
            [
                self.s[int(np.argmax(leg_arr == i))] if np.any(leg_arr == i) else np.nan
                for i in range(len(legs))
            ]
        )

    # -- queries -----------------------------------------------------------------------------

    def index(self, s: float) -> int:
        """Sample index at (or just before) arc length ``s``."""
        return int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 1))

    def point(self, s: float) -> PathPoint:
        """The desired path point at arc length ``s`` (linear interpolation)."""
        s = float(np.clip(s, 0.0, self.length))
        i = self.index(s)
        j = min(i + 1, len(self.s) - 1)
        t = 0.0 if j == i else (s - self.s[i]) / (self.s[j] - self.s[i])
        p = (1 - t) * self.points[i] + t * self.points[j]
        return PathPoint(float(p[0]), float(p[1]), float(self.heading[i]), float(self.speed[i]))

    def desired_speed(self, s: float) -> float:
        """The plan's desired speed at ``s`` [m/s] (no traffic, no lights)."""
        return float(self.speed[self.index(s)])

    def locate(
        self,
        position: np.ndarray,
        s_hint: float | None = None,
        window: tuple[float, float] = (-15.0, 40.0),
    ) -> tuple[float, float]:
        """Project ``position`` on the path: ``(s, lateral)``.

        With ``s_hint`` only the window around it is searched, so routes that pass near
        themselves (roundabouts, loops) cannot make progress jump.
        """
        if s_hint is None:
            lo, hi = 0, len(self.s) - 1
        else:
            lo = self.index(s_hint + window[0])
            hi = min(self.index(s_hint + window[1]) + 1, len(self.s) - 1)
        P = self.points[lo : hi + 1]
        d2 = np.sum((P - position) ** 2, axis=1)
        k = int(np.argmin(d2))
        i = lo + k
        # Refine on the adjacent segment.
        best_s, best_lat, best_d = self.s[i], 0.0, math.inf
        for a in (i - 1, i):
            if a < 0 or a + 1 >= len(self.points):
                continue
            p0, p1 = self.points[a], self.points[a + 1]
            seg = p1 - p0
            L2 = float(seg @ seg)
            t = float(np.clip((position - p0) @ seg / L2, 0.0, 1.0)) if L2 > 0 else 0.0
            q = p0 + t * seg
            d = float(np.linalg.norm(position - q))
            if d < best_d:
                cross = seg[0] * (position[1] - p0[1]) - seg[1] * (position[0] - p0[0])
                best_s = self.s[a] + t * math.sqrt(L2)
                best_lat = math.copysign(d, cross) if d > 0 else 0.0
                best_d = d
        if best_d == math.inf:
            best_lat = float(math.sqrt(d2[k]))
        return float(best_s), float(best_lat)

    def targets(self, s: float, x: float, y: float, heading: float) -> tuple[float, ...]:
        """The route ahead as target points: the desired path at ``s + d`` for each ``d`` of
        :data:`TARGET_DISTANCES`, in the ego frame, flattened as ``(forward_1, right_1, ...)``
        [m] (``right`` positive to the ego's right, like ``lateral``). This is the plan the base
        agents drive by, given to MOBC as CARLA agents get their route's target point
        (TransFuser, TCP): it says where the road goes next, not where other traffic is."""
        c, sn = math.cos(heading), math.sin(heading)
        out: list[float] = []
        for d in TARGET_DISTANCES:
            p = self.point(s + d)
            dx, dy = p.x - x, p.y - y
            # highway-env's y axis points "down": +heading turns toward +y, i.e. to the right.
            out += [dx * c + dy * sn, -dx * sn + dy * c]
        return tuple(out)

    def samples_ahead(self, s: float, horizon: float) -> tuple[np.ndarray, np.ndarray]:
        """Path points and their arc lengths in ``[s, s + horizon]``."""
        i, j = self.index(s), self.index(s + horizon) + 1
        return self.points[i:j], self.s[i:j]


def _has_lane(net: RoadNetwork, road: tuple[str, str], lane_id: int) -> bool:
    return lane_id < len(net.graph[road[0]][road[1]])


HORIZON_S = 3.0
"""Prediction horizon of both trajectories [s]: long enough to warn a supervisor (with a
0.3-0.8 s reaction) before a collision, short enough that constant-velocity predictions of
other traffic still mean something."""
STATIC_SPEED = 1.0
"""Below this ego speed [m/s] the current trajectory is checked against where the other
vehicles are, not where they are going: a car waiting at an entry does not run into the
traffic crossing in front of it."""
HORIZON_DT = 0.2
"""Time step of the predictions [s]."""
CLEARANCE_CAP = 10.0
"""Clearances are clipped to this [m]: beyond it nothing is near."""
DESIRED_GAP = 4.0
"""Standstill gap the desired trajectory keeps behind a stopped vehicle [m]."""


def idm(
    v: float, v0: float, gap: float | None, v_lead: float, a_max: float = 2.5, b: float = 3.0,
    s0: float = 2.5,
) -> float:  # fmt: skip
    """IDM acceleration [m/s^2] (T = 1.2 s, standstill gap ``s0``, delta = 4)."""
    v0 = max(v0, 0.1)
    acc = a_max * (1.0 - (max(v, 0.0) / v0) ** 4)
    if gap is not None:
        s_star = s0 + v * 1.2 + v * (v - v_lead) / (2 * math.sqrt(a_max * b))
        acc -= a_max * (max(s_star, 0.0) / max(gap, 0.1)) ** 2
    return acc


def horizon_times() -> np.ndarray:
    return np.arange(0.0, HORIZON_S + 1e-9, HORIZON_DT)


def current_trajectory(
    x: float, y: float, heading: float, speed: float, accel: float, yaw_rate: float
) -> tuple[np.ndarray, np.ndarray]:
    """The present motion continued: constant yaw rate, and constant speed, or constant
    deceleration to a stop when braking. Points (K, 2) and headings (K,) at
    :func:`horizon_times`. The yaw rate is applied as a curvature, so a stopped car does not
    turn on the spot.

    Braking is credited, acceleration is not extrapolated: a car pulling away behind a queue
    that is itself pulling away would otherwise be predicted to accelerate into it for 4 s (the
    main false alarm under the expert), and a car heading into something at speed reaches it
    at constant speed anyway."""
    t = horizon_times()
    a = float(np.clip(accel, -8.0, 0.0))
    # Distance travelled, with the speed floored at 0 (braking to a stop, then standing).
    t_stop = -speed / a if a < 0 else math.inf
    tt = np.minimum(t, t_stop)
    dist = speed * tt + 0.5 * a * tt * tt
    k = yaw_rate / max(speed, 1.0)  # curvature [1/m]
    h = heading + k * dist
    pts = np.empty((len(t), 2))
    if abs(k) < 1e-6:
        pts[:, 0] = x + dist * math.cos(heading)
        pts[:, 1] = y + dist * math.sin(heading)
    else:
        pts[:, 0] = x + (np.sin(h) - math.sin(heading)) / k
        pts[:, 1] = y - (np.cos(h) - math.cos(heading)) / k
    return pts, h


def path_leader(
    plan: RoutePlan, s: float, obstacles: np.ndarray, velocities: np.ndarray, horizon: float = 80.0
) -> tuple[float | None, float]:
    """Arc length [m] of the rear bumper of the nearest vehicle on the path ahead of ``s``
    (its centre within the ego's width of the path) and its speed along the path [m/s]."""
    if len(obstacles) == 0:
        return None, 0.0
    pts, ss = plan.samples_ahead(s, horizon)
    if len(pts) < 2:
        return None, 0.0
    d = np.linalg.norm(obstacles[:, None, :] - pts[None, :, :], axis=2)  # (N, M)
    k = d.argmin(axis=1)
    on = d[np.arange(len(obstacles)), k] < VEHICLE_WIDTH
    if not on.any():
        return None, 0.0
    idx = np.where(on)[0]
    j = idx[np.argmin(ss[k[idx]])]
    h = plan.heading[plan.index(ss[k[j]])]
    v_along = float(velocities[j] @ np.array([math.cos(h), math.sin(h)]))
    return float(ss[k[j]] - VEHICLE_LENGTH / 2), v_along


def desired_trajectory(
    plan: RoutePlan,
    s: float,
    speed: float,
    desired_speed: float,
    leader: tuple[float | None, float],
    stop_at: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plan's trajectory from arc length ``s``: along the path, IDM toward the desired speed
    (``desired_speed`` now, the profile ahead), behind ``leader`` (rear-bumper arc length and
    path speed, from :func:`path_leader`) and stopping at ``stop_at`` (a stop line's arc length)
    with :data:`DESIRED_GAP`. Points (K, 2), headings (K,) and speeds (K,) [m/s] at
    :func:`horizon_times`."""
    t = horizon_times()
    s_lead, v_lead = leader
    ss = np.empty(len(t))
    vs = np.empty(len(t))
    cur_s, v = s, max(speed, 0.0)
    front = VEHICLE_LENGTH / 2
    for i in range(len(t)):
        ss[i], vs[i] = cur_s, v
        if i == len(t) - 1:
            break
        v0 = min(desired_speed, plan.desired_speed(cur_s)) if i else desired_speed
        gap, vl = None, 0.0
        if s_lead is not None:
            gap, vl = s_lead + v_lead * t[i] - (cur_s + front), v_lead
        if stop_at is not None and (gap is None or stop_at - (cur_s + front) < gap):
            gap, vl = stop_at - (cur_s + front) + DESIRED_GAP - 1.0, 0.0
        a = idm(v, max(v0, 0.5), None if gap is None else max(gap, 0.05), vl, s0=DESIRED_GAP)
        v_next = max(v + a * HORIZON_DT, 0.0)
        cur_s += 0.5 * (v + v_next) * HORIZON_DT
        v = v_next
    idx = np.clip(np.searchsorted(plan.s, ss, side="right") - 1, 0, len(plan.s) - 1)
    nxt = np.minimum(idx + 1, len(plan.s) - 1)
    seg = np.maximum(plan.s[nxt] - plan.s[idx], 1e-9)
    w = np.clip((np.clip(ss, 0, plan.length) - plan.s[idx]) / seg, 0.0, 1.0)[:, None]
    pts = (1 - w) * plan.points[idx] + w * plan.points[nxt]
    return pts, plan.heading[idx], vs


def min_clearance(
    pts: np.ndarray,
    headings: np.ndarray,
    obstacles: np.ndarray,
    velocities: np.ndarray,
    static: bool = False,
) -> float:
    """Smallest bumper-to-bumper gap [m] over the horizon between the ego following
    ``pts``/``headings`` and the obstacles (centres (N, 2), velocities (N, 2), predicted at
    constant velocity) that overlap the ego's width in its frame; 0 means contact. Clipped to
    :data:`CLEARANCE_CAP`."""
    if len(obstacles) == 0:
        return CLEARANCE_CAP
    t = horizon_times()[: len(pts)]
    if static:  # see STATIC_SPEED
        t = np.zeros_like(t)
    o = obstacles[:, None, :] + velocities[:, None, :] * t[None, :, None]  # (N, K, 2)
    rel = o - pts[None, :, :]
    c, s_ = np.cos(headings)[None, :], np.sin(headings)[None, :]
    dx = rel[..., 0] * c + rel[..., 1] * s_
    dy = -rel[..., 0] * s_ + rel[..., 1] * c
    # Hazards ahead only: a vehicle behind the ego now (closing from the rear, predicted at
    # constant velocity as if it would not brake) is not the ego's trajectory running into it.
    ahead = dx[:, :1] > -VEHICLE_LENGTH / 2
    relevant = (np.abs(dy) < VEHICLE_WIDTH) & (dx > -VEHICLE_LENGTH) & ahead
    if not relevant.any():
        return CLEARANCE_CAP
    gap = np.maximum(np.abs(dx[relevant]) - VEHICLE_LENGTH, 0.0)
    return float(min(gap.min(), CLEARANCE_CAP))
