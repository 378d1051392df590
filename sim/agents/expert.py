"""The privileged expert: follows the route plan and its instructions, obeys lights, yields at
roundabouts, keeps gaps with IDM, and changes lanes only into safe gaps.

It reads the full simulator state (``observation.privileged``). It is the teacher for D_Init and
the basis of the simulated supervisors.

* Lateral: pure pursuit on the desired path (look-ahead 5-14 m, growing with speed), converted
  to a front-wheel angle through highway-env's bicycle model (beta = arctan(tan(delta) / 2),
  yaw rate = v sin(beta) / (L / 2)).
* Longitudinal: the IDM law toward the plan's desired speed, with the nearest vehicle in the
  path corridor as leader, and virtual stopped leaders at red (or stoppable yellow) stop lines
  and at busy roundabout entries.
* Lane changes: while a planned lane change is ahead and the target lane has a vehicle alongside
  or closing from behind, it holds its current lane (and slows a little to open a gap); a change
  already under way is aborted (back to the origin lane) while a vehicle overlaps the ego in the
  target lane, instead of committing into the occupied gap.
* **Safety layer** (:func:`safety_brake`, also applied to a simulated supervisor's manual
  control): the leader is the nearer of the plan-corridor leader and the vehicle on the
  *current* trajectory (the present heading and yaw rate, which is where the car goes while it
  is still off the plan); below :data:`TTC_FULL_BRAKE` of time to contact, or when stopping
  needs more than :data:`HARD_DECEL`, it brakes fully; when stopping needs more than
  :data:`SOFT_DECEL` it cuts the throttle and brakes at least that hard (with a 30 % margin).
  IDM alone brakes late after a cut-in or after a takeover handed it a car closing fast.
"""

from __future__ import annotations

import math

import numpy as np

from sim.agents.base import register
from sim.road.plan import idm
from sim.road.routes import BuiltRoute
from sim.world.control import BRAKE_DECEL, STEER_MAX_RAD, THROTTLE_ACCEL, Action
from sim.world.core import Observation, World, wrap
from sim.world.traffic import ring_busy

HALF_WB = 2.5  # highway-env's LENGTH / 2 [m]
TTC_FULL_BRAKE = 1.5
"""Time to contact [s] below which the safety layer brakes fully."""
HARD_DECEL = 5.0
"""Deceleration needed to stop behind the leader [m/s^2] above which it brakes fully."""
SOFT_DECEL = 1.5
"""... above which it cuts the throttle and brakes at least that hard [m/s^2]."""
STOP_MARGIN = 1.5
"""Bumper gap [m] the safety layer plans to stop at."""
CREEP_GAP = 1.0
"""Bumper gap [m] to a vehicle ahead below which the safety layer allows no throttle."""
CRAWL_SPEED = 2.0
"""Below this speed [m/s] a vehicle anywhere just in front counts for :data:`CREEP_GAP`."""
FRONT_HALF_WIDTH = 2.5
"""Half width [m] of the region in front of the ego that :func:`front_gap` looks at (a car's
width and the sideways sweep of the nose under full lock)."""


def trajectory_leader(w: World) -> tuple[float | None, float]:
    """Bumper gap [m] and closing speed [m/s] of the nearest vehicle on the ego's *current*
    trajectory (its heading bent by the present yaw rate), within 60 m."""
    ego = w.ego
    v = float(ego.speed)
    obstacles, velocities = w.obstacle_states(60.0)
    if len(obstacles) == 0:
        return None, 0.0
    h = float(ego.heading)
    c, s_ = math.cos(h), math.sin(h)
    rel = obstacles - np.asarray(ego.position, dtype=np.float64)
    dx = rel[:, 0] * c + rel[:, 1] * s_
    dy = -rel[:, 0] * s_ + rel[:, 1] * c
    k = float(w.motion.yaw_rate) / max(v, 3.0) if w.motion is not None else 0.0
    lat = dy - 0.5 * k * dx * dx  # offset from the arc of constant curvature
    v_along = velocities[:, 0] * c + velocities[:, 1] * s_
    # Oncoming traffic is left out: on a curve the arc sweeps the opposite lane, and braking
    # for a car that passes in its own lane is a false stop.
    on = (dx > 0.0) & (np.abs(lat) < 2.2) & (v_along > -1.0)
    if not on.any():
        return None, 0.0
    j = int(np.argmin(np.where(on, dx, np.inf)))
    return max(float(dx[j]) - 5.0, 0.0), v - float(v_along[j])


def front_gap(w: World) -> float | None:
    """Bumper gap [m] to the nearest vehicle just in front of the ego, whatever its heading
    or the ego's yaw rate (within :data:`FRONT_HALF_WIDTH` to either side), or None."""
    ego = w.ego
    obstacles, _ = w.obstacle_states(15.0)
    if len(obstacles) == 0:
        return None
    h = float(ego.heading)
    c, s_ = math.cos(h), math.sin(h)
    rel = obstacles - np.asarray(ego.position, dtype=np.float64)
    dx = rel[:, 0] * c + rel[:, 1] * s_
    dy = -rel[:, 0] * s_ + rel[:, 1] * c
    on = (dx > 0.0) & (np.abs(dy) < FRONT_HALF_WIDTH)
    if not on.any():
        return None
    return max(float(dx[on].min()) - 5.0, 0.0)


def stopping_need(gap: float | None, closing: float) -> tuple[float, float]:
    """(deceleration needed to stop ``STOP_MARGIN`` behind a leader [m/s^2], time to contact
    [s]) for a bumper ``gap`` and ``closing`` speed; (0, inf) when nothing closes in."""
    if gap is None or closing <= 0.0:
        return 0.0, math.inf
    return closing * closing / (2.0 * max(gap - STOP_MARGIN, 0.3)), gap / closing


def safety_brake(w: World, action: Action, plan_leader: tuple[float | None, float]) -> Action:
    """``action`` with the safety layer applied (module docstring). ``plan_leader`` is the
    plan-corridor leader's (gap, speed along the path), :meth:`ExpertAgent._leader`."""
    v = float(w.ego.speed)
    g1, vl = plan_leader
    need, ttc = stopping_need(g1, v - vl)
    g2, closing = trajectory_leader(w)
    need2, ttc2 = stopping_need(g2, closing)
    need, ttc = max(need, need2), min(ttc, ttc2)
    # (A gap of exactly 0 is touching too: `g1 or g2` read 0.0 as "no leader".) At a crawl the
    # nose sweeps sideways under full lock, and the current trajectory's leader comes and goes
    # with the heading: a vehicle anywhere just in front counts.
    gaps = [g for g in (g1, g2, front_gap(w) if v < CRAWL_SPEED else None) if g is not None]
    touching = bool(gaps) and min(gaps) < CREEP_GAP
    if ttc < TTC_FULL_BRAKE or need > HARD_DECEL or (touching and action.throttle > 0):
        # Within CREEP_GAP of a vehicle ahead no throttle at all: alternating throttle and
        # brake at a standstill creeps into it.
        return Action.clipped(action.steer, 0.0, 1.0)
    if need > SOFT_DECEL:
        return Action.clipped(action.steer, 0.0, max(action.brake, 1.3 * need / BRAKE_DECEL))
    return action


def pursuit_steer(ex: float, ey: float, heading: float, tx: float, ty: float) -> float:
    """Normalised steer that puts the car on the arc through the target point."""
    dx, dy = tx - ex, ty - ey
    ld = max(math.hypot(dx, dy), 1e-3)
    alpha = wrap(math.atan2(dy, dx) - heading)
    kappa = 2.0 * math.sin(alpha) / ld
    beta = math.asin(float(np.clip(kappa * HALF_WB, -0.99, 0.99)))
    delta = math.atan(2.0 * math.tan(beta))
    return float(np.clip(delta / STEER_MAX_RAD, -1.0, 1.0))


def accel_to_action(steer: float, accel: float) -> Action:
    if accel >= 0:
        return Action.clipped(steer, accel / THROTTLE_ACCEL, 0.0)
    return Action.clipped(steer, 0.0, -accel / BRAKE_DECEL)


@register("expert")
class ExpertAgent:
    """Privileged rule-based driver (see module docstring)."""

    description = (
        "Privileged rule-based planner: the reference driver, and the simulated supervisors' hands."
    )

    name = "expert"
    privileged = True
    needs_cameras = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self.route: BuiltRoute | None = None

    def reset(self, route: BuiltRoute) -> None:
        self.route = route
        legs = route.legs
        self._changes: list[tuple[float, int, int]] = []  # (s at leg boundary, from id, to id)
        for i in range(len(legs) - 1):
            if legs[i].lane[2] != legs[i + 1].lane[2]:
                self._changes.append(
                    (float(route.plan.leg_s0[i + 1]), legs[i].lane[2], legs[i + 1].lane[2])
                )
        self._yield_s = []
        for i, leg in enumerate(legs):
            if leg.lane[:2] in {y.entry for y in route.builder.yields}:
                yp = next(y for y in route.builder.yields if y.entry == leg.lane[:2])
                self._yield_s.append((float(route.plan.leg_s0[i] + (leg.lon1 - leg.lon0)), yp))

    def act(self, obs: Observation) -> Action:
        w = obs.privileged
        if w is None:
            raise ValueError("the expert is privileged: pass observe(world, privileged=True)")
        return self.drive(w, obs)

    # -------------------------------------------------------------------------------------

    def drive(self, w: World, obs: Observation) -> Action:
        ego, plan, q = w.ego, w.route.plan, obs.plan
        v = float(ego.speed)
        ex, ey, h = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
        s = q.s
        ld = float(np.clip(4.0 + 0.35 * v, 5.0, 14.0))
        tgt = plan.point(s + ld)
        tx, ty = tgt.x, tgt.y
        v0 = plan.desired_speed(s)
        hold = self._unsafe_lane_change(w, s, v)
        if hold is not None:
            lane = hold
            lon = lane.local_coordinates(ego.position)[0]
            p = lane.position(lon + ld, 0.0)
            tx, ty = float(p[0]), float(p[1])
            v0 = 0.85 * v0
        steer = pursuit_steer(ex, ey, h, tx, ty)
        gap, v_lead = self._leader(w, s, v)
        # Lights.
        if q.light_ahead in ("red", "yellow"):
            stop_gap = q.light_distance - HALF_WB - 1.0
            if q.light_ahead == "red" or stop_gap > v * v / (2 * 4.0):
                if gap is None or stop_gap < gap:
                    gap, v_lead = max(stop_gap, 0.05), 0.0
        # Roundabout entries.
        for s_entry, yp in self._yield_s:
            d = s_entry - s - HALF_WB - 6.0
            if -1.0 < d < 25.0 and ring_busy(w.road, yp, ego):
                if gap is None or d < gap:
                    gap, v_lead = max(d, 0.05), 0.0
        # Holding at the end of an acceleration lane must not overrun it.
        if hold is not None:
            lane = hold
            lon = lane.local_coordinates(ego.position)[0]
            nxt = w.road.network.graph.get(ego.lane_index[1], {})
            if not any(ego.lane_index[2] < len(ls) for ls in nxt.values()):
                d_end = lane.length - lon - HALF_WB - 1.0
                if gap is None or d_end < gap:
                    gap, v_lead = max(d_end, 0.05), 0.0
        acc = idm(v, v0, gap, v_lead)
        return safety_brake(w, accel_to_action(steer, acc), self._leader(w, s, v))

    def _leader(self, w: World, s: float, v: float) -> tuple[float | None, float]:
        """Bumper gap [m] and speed along the path [m/s] of the nearest vehicle in the corridor
        of the desired path ahead (look-ahead grows with speed)."""
        plan = w.route.plan
        horizon = max(40.0, 3.5 * v + 20.0)
        pts, ss = plan.samples_ahead(s, horizon)
        best, best_v = None, 0.0
        for o in w.road.vehicles:
            if o is w.ego:
                continue
            d = o.position - w.ego.position
            if d @ d > (horizon + 10) ** 2:
                continue
            dist = np.linalg.norm(pts - o.position, axis=1)
            j = int(np.argmin(dist))
            if (
                dist[j] > 2.2
                or j == 0
                and ss[0] > 0
                and float(d @ np.array([math.cos(w.ego.heading), math.sin(w.ego.heading)])) < 0
            ):
                continue
            gap = float(ss[j] - s) - 5.0
            if gap < -4.0:
                continue
            hd = plan.heading[plan.index(ss[j])]
            vl = float(o.speed * math.cos(o.heading - hd))
            if best is None or gap < best:
                best, best_v = gap, vl
        if best is not None:
            best = max(best, 0.05)
        return best, best_v

    def _unsafe_lane_change(self, w: World, s: float, v: float):
        """The lane to hold if a planned lane change is near and unsafe, else None."""
        for s_lc, a, b in self._changes:
            if not (s_lc - 45.0 <= s <= s_lc + 30.0):
                continue
            ego = w.ego
            road = ego.lane_index[:2]
            graph = w.road.network.graph[road[0]][road[1]]
            if b >= len(graph) or a >= len(graph):
                return None
            origin, target = graph[a], graph[b]
            lon_o, lat_o = origin.local_coordinates(ego.position)
            committed = abs(lat_o) > 3.0  # nearly in the target lane: commit, unless blocked
            lon_e = target.local_coordinates(ego.position)[0]
            for o in w.road.vehicles:
                if o is ego:
                    continue
                lon, lat = target.local_coordinates(o.position)
                if abs(lat) > 2.5:
                    continue
                rel = lon - lon_e
                closing = max(float(o.speed) - v, 0.0)
                if committed:
                    if abs(rel) < 5.5:  # it overlaps the ego: abort rather than merge into it
                        return origin
                elif -(8.0 + 2.5 * closing) < rel < 8.0:
                    return origin
            return None
        return None
