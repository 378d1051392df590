"""The command-following controller: drives from the map and high-level commands only.

It is what *prompt takeover* executes, and the skeleton of the base agents. It reads the lane
graph of the route's map (not the planned route) and the perception output, and understands:

    keep_lane, change_lane_left, change_lane_right, slow_down, speed_up, stop, go,
    turn_left, turn_right, turn_straight (at the next intersection),
    take_exit (the next exit ramp on the right), roundabout_exit_N (N = 1, 2, 3)

Branch commands (turns, exits) wait for the next junction of their kind and are *done* once the
ego is on the chosen branch; lane changes are done when the ego is centred in the new lane; a
command that cannot apply (no lane there, no such junction ahead) is reported *impossible* with a
reason. With no command pending, the controller keeps its lane and goes straight on (it keeps
circulating in a roundabout, which is why a missed exit instruction is a visible failure).

Lateral control is pure pursuit on the chosen lane (longer look-ahead while changing lanes);
longitudinal control is IDM toward the lane speed limit (capped for curvature) with the nearest
detected object on the chosen path as leader, stops at red lights (when told to obey them), and
yields at roundabout entries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.agents.expert import HALF_WB, accel_to_action, pursuit_steer
from sim.road.network import LaneGrid, LaneIndex
from sim.road.plan import A_LAT_MAX, idm
from sim.road.routes import BuiltRoute
from sim.sensors.perception import Perception
from sim.world.control import Action
from sim.world.core import wrap

COMMANDS = (
    "keep_lane",
    "change_lane_left",
    "change_lane_right",
    "slow_down",
    "speed_up",
    "stop",
    "go",
    "turn_left",
    "turn_right",
    "turn_straight",
    "take_exit",
    "roundabout_exit_1",
    "roundabout_exit_2",
    "roundabout_exit_3",
)
BRANCH_COMMANDS = {"turn_left", "turn_right", "turn_straight", "take_exit"} | {
    f"roundabout_exit_{n}" for n in (1, 2, 3)
}


@dataclass
class CommandState:
    """The status of the last command given to the controller."""

    command: str
    status: str = "active"
    """active | done | impossible"""
    message: str = ""


class CommandController:
    """Map- and perception-based driving that executes high-level commands (see module doc)."""

    def __init__(self, route: BuiltRoute) -> None:
        self.route = route
        self.net = route.builder.net
        self.kind = route.builder.road_kind
        self.grid = LaneGrid(self.net)
        self.yields = {y.entry: y for y in route.builder.yields}
        self.reset()

    def reset(self) -> None:
        self.target_id: int | None = None
        self.branch: str | None = None
        self.ring_exits_seen = 0
        self._last_ring_node: str | None = None
        self._speed = 0.0
        self.speed_hold = 1.0
        self.speed_factor = 1.0
        self.stopped = False
        self.state: CommandState | None = None
        self._branch_road: tuple[str, str] | None = None
        self.obey_lights = True
        self.check_gaps = True
        self.reaction_gap = 0.0
        self._applied: tuple[str, str] | None = None
        self._pieces: list[tuple[LaneIndex, float, float]] = []

    # -- commands ------------------------------------------------------------------------

    def command(
        self, cmd: str, lane: LaneIndex | None = None, position: tuple[float, float] | None = None
    ) -> CommandState:
        """Give a command; returns its state (``impossible`` with a reason when it cannot apply)."""
        if cmd not in COMMANDS:
            raise ValueError(f"unknown command {cmd!r}; known: {', '.join(COMMANDS)}")
        st = CommandState(cmd)
        if cmd in ("change_lane_left", "change_lane_right"):
            if lane is None:
                st.status, st.message = "impossible", "ego lane unknown"
            else:
                n = len(self.net.graph[lane[0]][lane[1]])
                cur = self.target_id if self.target_id is not None else lane[2]
                new = cur - 1 if cmd.endswith("left") else cur + 1
                if not 0 <= new < n:
                    side = "left" if cmd.endswith("left") else "right"
                    st.status, st.message = "impossible", f"there is no lane to the {side}"
                else:
                    self.target_id = new
        elif cmd == "keep_lane":
            self.target_id = None
            st.status = "done"
        elif cmd == "slow_down":
            self.speed_factor = max(0.3, self.speed_factor * 0.7)
            st.status = "done"
        elif cmd == "speed_up":
            self.speed_factor = min(1.15, self.speed_factor / 0.7)
            st.status = "done"
        elif cmd == "stop":
            self.stopped = True
        elif cmd == "go":
            self.stopped = False
            self.speed_factor = 1.0
            st.status = "done"
        else:
            prev = (self.branch, self.ring_exits_seen, self._branch_road)
            self.branch = cmd
            self.ring_exits_seen = 0
            self._branch_road = None
            if lane is not None:
                ln = self.net.get_lane(lane)
                lon = ln.local_coordinates(np.array(position))[0] if position is not None else 0.0
                self.path_ahead(lane, lon, 400.0)
                if self._applied is None:
                    self.branch, self.ring_exits_seen, self._branch_road = prev
                    st.status = "impossible"
                    st.message = f"no junction for {cmd!r} within 400 m on the road ahead"
        self.state = st
        return st

    # -- driving -------------------------------------------------------------------------

    def lane_of(self, x: float, y: float, heading: float) -> LaneIndex:
        """The ego's lane. It sticks to the lanes the controller planned last step, so at a
        diverge the ego is not re-assigned to the branch it is not taking; it re-localises on
        the map when it has left them."""
        p = np.array([x, y])
        for idx, _, _ in self._pieces[:3]:
            ln = self.net.get_lane(idx)
            lon, lat = ln.local_coordinates(p)
            if -0.5 <= lon <= ln.length + 0.1 and abs(lat) < ln.width_at(lon) / 2 + 0.8:
                return idx
        return self.grid.closest(p, heading)

    def _is_ring_exit(self, node: str, from_road: tuple[str, str]) -> bool:
        """A ring node where an exit fillet leaves (two successors, arriving on the ring)."""
        return self.kind.get(from_road) == "roundabout" and len(self.net.graph.get(node, {})) == 2

    def _choose(
        self, node: str, in_heading: float, from_road: tuple[str, str], exits: int
    ) -> tuple[str | None, int]:
        """The next road from ``node`` (by the pending branch command, else straight on), and the
        count of ring exits reached so far including this node. Records where the pending branch
        command applies in ``self._applied``."""
        succ = list(self.net.graph.get(node, {}).keys())
        if not succ:
            return None, exits
        ring_exit = self._is_ring_exit(node, from_road)
        if ring_exit:
            exits += 1
        if len(succ) == 1:
            return succ[0], exits

        def turn(b: str) -> float:
            lane = self.net.graph[node][b][0]
            return wrap(lane.heading_at(lane.length) - in_heading)

        kinds = {b: self.kind.get((node, b), "") for b in succ}
        b = self.branch
        if b is not None:
            junction = len(succ) == 3 and all(kinds[x] in ("urban", "turn") for x in succ)
            if b.startswith("turn_") and junction:
                if b == "turn_left":
                    return self._apply(node, min(succ, key=turn)), exits
                if b == "turn_right":
                    return self._apply(node, max(succ, key=turn)), exits
                return self._apply(node, min(succ, key=lambda x: abs(turn(x)))), exits
            if b == "take_exit" and any(kinds[x] == "exit_ramp" for x in succ):
                return self._apply(node, next(x for x in succ if kinds[x] == "exit_ramp")), exits
            if b.startswith("roundabout_exit_") and ring_exit and exits == int(b[-1]):
                return self._apply(node, max(succ, key=turn)), exits  # the exit fillet turns right
        if ring_exit:
            return min(succ, key=turn), exits  # keep circulating (the ring turns left)
        return min(succ, key=lambda x: abs(turn(x))), exits

    def _apply(self, node: str, choice: str) -> str:
        if self._applied is None:
            self._applied = (node, choice)
        return choice

    def path_ahead(
        self, lane: LaneIndex, lon: float, horizon: float
    ) -> list[tuple[LaneIndex, float, float]]:
        """Lanes the controller will drive through: ``(lane, lon0, lon1)`` pieces, ``horizon`` m."""
        out = []
        idx = lane
        if self.target_id is not None and self.target_id < len(self.net.graph[idx[0]][idx[1]]):
            idx = (idx[0], idx[1], self.target_id)
        cur_lon = lon
        left = horizon
        exits = self.ring_exits_seen
        self._applied = None
        for _ in range(12):
            ln = self.net.get_lane(idx)
            seg = max(min(left, ln.length - cur_lon), 0.0)
            out.append((idx, cur_lon, cur_lon + seg))
            left -= seg
            if left <= 0:
                break
            nxt, exits = self._choose(idx[1], ln.heading_at(ln.length), idx[:2], exits)
            if nxt is None:
                break
            n_next = len(self.net.graph[idx[1]][nxt])
            if n_next == len(self.net.graph[idx[0]][idx[1]]):
                nid = idx[2]
            else:
                end = ln.position(ln.length, 0.0)
                nid = min(range(n_next), key=lambda i: self.net.graph[idx[1]][nxt][i].distance(end))
            idx = (idx[1], nxt, nid)
            cur_lon = 0.0
        return out

    def _point_on(self, pieces, dist: float) -> np.ndarray:
        for idx, lo, hi in pieces:
            if dist <= hi - lo:
                return self.net.get_lane(idx).position(lo + dist, 0.0)
            dist -= hi - lo
        idx, lo, hi = pieces[-1]
        return self.net.get_lane(idx).position(hi, 0.0)

    def _update_progress(self, lane: LaneIndex, lat: float) -> None:
        st = self.state
        road = lane[:2]
        if self.branch is not None and self._branch_road is not None and road == self._branch_road:
            if st is not None and st.command == self.branch:
                st.status = "done"
            self.branch = None
            self._branch_road = None
        if st is None or st.status != "active":
            return
        if st.command in ("change_lane_left", "change_lane_right"):
            if self.target_id is not None and lane[2] == self.target_id and abs(lat) < 0.6:
                st.status = "done"
                self.target_id = None
        elif st.command == "stop" and self._speed < 0.1:
            st.status = "done"

    def drive(
        self, x: float, y: float, heading: float, speed: float, perception: Perception
    ) -> Action:
        """One control step from the ego pose and perception."""
        self._speed = speed
        lane = self.lane_of(x, y, heading)
        ln = self.net.get_lane(lane)
        lon, lat = ln.local_coordinates(np.array([x, y]))
        self._update_progress(lane, lat)
        self._track_ring(lane)
        if self.target_id is not None and lane[2] == self.target_id and abs(lat) < 0.6:
            self.target_id = None  # reached the lane it was changing to
        if self.branch == "take_exit":
            # Work toward the rightmost lane (then the deceleration lane), one lane at a time.
            n = len(self.net.graph[lane[0]][lane[1]])
            if lane[2] < n - 1 and self.target_id is None:
                self.target_id = lane[2] + 1
        pieces = self.path_ahead(lane, lon, max(60.0, 4.0 * speed + 30.0))
        self._pieces = pieces
        if self.branch is not None and self._applied is not None:
            self._branch_road = self._applied
        changing = self.target_id is not None and self.target_id != lane[2]
        ld = float(np.clip(4.0 + 0.35 * speed, 5.0, 14.0))
        hold = (
            changing
            and self.check_gaps
            and not self._gap_ok(lane, self.target_id, x, y, speed, perception)
        )
        if hold:
            # Keep the current lane until the gap opens (a little slower, to let it open).
            pieces = [(lane, lon, min(ln.length, lon + 60.0)), *pieces[1:]]
            self.speed_hold = 0.9
        else:
            self.speed_hold = 1.0
        if changing and not hold:
            ld = max(ld, 1.2 * speed + 8.0)
        tx, ty = self._point_on(pieces, ld)
        steer = pursuit_steer(x, y, heading, float(tx), float(ty))
        # Speed: limits and curvature along the path ahead.
        v0 = self._v_profile(pieces, speed) * self.speed_factor * self.speed_hold
        if self.stopped:
            v0 = 0.0
        gap, v_lead = self._leader(pieces, x, y, perception)
        if self.reaction_gap > 0 and gap is not None:
            gap = gap + self.reaction_gap * max(speed - v_lead, 0.0)
        if self.obey_lights and perception.light_state in ("red", "yellow"):
            stop_gap = perception.light_distance - HALF_WB - 1.0
            if perception.light_state == "red" or stop_gap > speed * speed / 8.0:
                if gap is None or stop_gap < gap:
                    gap, v_lead = max(stop_gap, 0.05), 0.0
        yp = self._next_yield(pieces)
        if yp is not None:
            d, point, ring = yp
            if -1.0 < d < 25.0 and ring_busy_detected(self, ring, point, perception):
                if gap is None or d < gap:
                    gap, v_lead = max(d, 0.05), 0.0
        if self.stopped and speed > 0.5:
            gap = min(gap, 2.0 * speed) if gap is not None else 2.0 * speed
            v_lead = 0.0
        acc = idm(speed, max(v0, 0.01), gap, v_lead)
        if self.stopped:
            acc = min(acc, -1.5 * speed)
        return accel_to_action(steer, acc)

    def _track_ring(self, lane: LaneIndex) -> None:
        """Count the ring exits the ego has driven past (their node is behind it now)."""
        node = lane[0]
        if node == self._last_ring_node:
            return
        self._last_ring_node = node
        prev_roads = [(a, node) for a, tos in self.net.graph.items() if node in tos]
        if self.kind.get(lane[:2]) == "roundabout" and any(
            self._is_ring_exit(node, r) for r in prev_roads
        ):
            self.ring_exits_seen += 1

    def _gap_ok(
        self, lane: LaneIndex, target: int, x: float, y: float, speed: float, perception: Perception
    ) -> bool:
        """Whether the target lane has room: nobody alongside or closing fast from behind."""
        roads = self.net.graph[lane[0]][lane[1]]
        if target >= len(roads):
            return True
        tl = roads[target]
        lon_e = tl.local_coordinates(np.array([x, y]))[0]
        for o in perception.objects:
            lon, lat = tl.local_coordinates(np.array([o.x, o.y]))
            if abs(lat) > 2.5:
                continue
            rel = lon - lon_e
            closing = max(o.speed - speed, 0.0)
            if -(8.0 + 2.5 * closing) < rel < 8.0:
                return False
        return True

    def _v_profile(self, pieces, speed: float) -> float:
        v = math.inf
        dist = 0.0
        for idx, lo, hi in pieces:
            ln = self.net.get_lane(idx)
            lim = ln.speed_limit
            r = getattr(ln, "radius", None)
            if r:
                lim = min(lim, math.sqrt(A_LAT_MAX * r))
            # Anticipate: the speed we may have now to reach ``lim`` at ``dist`` braking at 2 m/s^2.
            v = min(v, math.sqrt(lim * lim + 2 * 2.0 * max(dist, 0.0)))
            dist += hi - lo
        return float(v)

    def _leader(
        self, pieces, x: float, y: float, perception: Perception
    ) -> tuple[float | None, float]:
        P = perception.positions()
        if len(P) == 0:
            return None, 0.0
        pts, ss = [], []
        acc = 0.0
        for idx, lo, hi in pieces:
            ln = self.net.get_lane(idx)
            for s in np.arange(lo, hi, 1.0):
                pts.append(ln.position(float(s), 0.0))
                ss.append(acc + (s - lo))
            acc += hi - lo
        if not pts:
            return None, 0.0
        pts_a, ss_a = np.array(pts), np.array(ss)
        d = np.linalg.norm(P[:, None, :] - pts_a[None], axis=2)
        best, best_v = None, 0.0
        for k, o in enumerate(perception.objects):
            j = int(np.argmin(d[k]))
            if d[k, j] > 2.2 or ss_a[j] < 0.5 and np.hypot(o.x - x, o.y - y) < 1.0:
                continue
            gap = float(ss_a[j]) - 5.0
            if gap < -4.0:
                continue
            if best is None or gap < best:
                best = gap
                best_v = float(o.speed)
        if best is not None:
            best = max(best, 0.05)
        return best, best_v

    def _next_yield(self, pieces):
        dist = 0.0
        for idx, lo, hi in pieces:
            yp = self.yields.get(idx[:2])
            if yp is not None:
                ln = self.net.get_lane(idx)
                return dist + (ln.length - lo) - HALF_WB - 6.0, yp.merge_point, yp
            dist += hi - lo
        return None


def ring_busy_detected(
    ctrl: CommandController, yp, point: np.ndarray, perception: Perception
) -> bool:
    """The yield rule from detections: an object on the ring upstream of the entry within 2.5 s,
    or one just downstream of the merge point."""
    for o in perception.objects:
        p = np.array([o.x, o.y])
        key = ctrl.grid.closest(p, o.heading)[:2]
        dist = float(np.linalg.norm(p - point))
        if key in yp.circle_downstream and dist < 12.0:
            return True
        if key in yp.circle_upstream and (dist < 6.0 or dist < 2.5 * max(o.speed, 3.0)):
            return True
    return False
