"""Vehicles and background traffic: the ego, light-aware IDM/MOBIL traffic, and its spawner.

Background traffic is highway-env's :class:`IDMVehicle` (IDM longitudinal, MOBIL lane changes),
extended in two ways: it stops for red and yellow lights at stop lines (a yellow light only if it
can still stop comfortably), and it yields at roundabout entries. Both act as a virtual stopped
leader in the IDM law, so the car model itself is unchanged.

All vehicles find their lane through the route's :class:`sim.road.network.LaneGrid` instead of
highway-env's scan over every lane of the network (the same answer, for nearby lanes only).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from sim.road.network import Intersection, LaneGrid, NetBuilder, YieldPoint
from sim.world.occupancy import Occupancy

if TYPE_CHECKING:
    from collections.abc import Callable


NEIGHBOUR_RANGE_2 = 150.0 * 150.0
"""Squared distance beyond which a vehicle is never a leader or follower [m^2]."""


class TrafficRoad(Road):
    """A highway-env Road with a lane grid, lights and yield points attached, a neighbour
    search that reads each lane's vehicles from an index built once a step (``occupancy``),
    and a collision pass that skips pairs too far apart to touch (both give highway-env's
    answers)."""

    def __init__(self, builder: NetBuilder, np_random: np.random.RandomState) -> None:
        super().__init__(
            network=builder.net,
            vehicles=[],
            np_random=np_random,
            record_history=False,
            neighbour_vehicles_connected_lanes=True,
        )
        self.grid = LaneGrid(builder.net)
        self.builder = builder
        self.time = 0.0
        self.light_of: dict[tuple[str, str], Intersection] = {
            ap: inter for inter in builder.intersections for ap in inter.approaches
        }
        self.yield_of: dict[tuple[str, str], YieldPoint] = {y.entry: y for y in builder.yields}
        self._prev: dict[str, list[tuple[str, int]]] = {}
        self._occupancy = Occupancy()
        for a, tos in builder.net.graph.items():
            for b in tos:
                self._prev.setdefault(b, []).append((a, len(tos[b])))

    def step(self, dt: float) -> None:
        """highway-env's step (every vehicle moves, then every pair is checked for a
        collision), with the pairs that are too far apart to touch left out: for those its
        ``handle_collisions`` returns at its own distance test, so the outcome is the same."""
        vehicles = self.vehicles
        for vehicle in vehicles:
            vehicle.step(dt)
        n = len(vehicles)
        if n > 1:
            pos = np.array([v.position for v in vehicles], dtype=float)
            reach = np.array([v.diagonal / 2 + abs(v.speed) * dt for v in vehicles])
            d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
            # 1 m of slack over highway-env's own bound, so rounding never skips a real test
            lim = reach[:, None] + reach[None, :] + 1.0
            near = np.argwhere(np.triu(d2 <= lim * lim, k=1))
            for i, j in near:
                vehicles[i].handle_collisions(vehicles[j], dt)
        for vehicle in vehicles:
            for other in self.objects:
                vehicle.handle_collisions(other, dt)

    def light_state(self, road: tuple[str, str]) -> str | None:
        inter = self.light_of.get(road)
        return inter.state(road, self.time) if inter else None

    def act(self) -> None:
        """Every vehicle decides (highway-env's act), with the lanes' occupancy frozen: nothing
        moves until :meth:`step`, so each lane's vehicles are found once (``occupancy``)."""
        self._occupancy.freeze(self.vehicles)
        try:
            super().act()
        finally:
            self._occupancy.thaw()

    def neighbour_vehicles(self, vehicle, lane_index=None):  # type: ignore[override]
        """The vehicles ahead of and behind ``vehicle`` on ``lane_index`` (its own lane by
        default), searching the lane, the lanes that follow it and those that lead into it, as
        highway-env's search with connected lanes does; vehicles beyond 150 m are ignored."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        offsets = self._search_lanes(lane_index)
        s = offsets[0][0].local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for v, s_v in self._candidates(vehicle, offsets):
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def _search_lanes(self, lane_index) -> list[tuple[object, float]]:
        """(lane, offset of its coordinates) for the lane, the lanes it leads into and the
        lanes that lead into it, the lane first."""
        net = self.network
        lane = net.get_lane(lane_index)
        _from, _to, _id = lane_index
        offsets = [(lane, 0.0)]
        for nxt in net.graph.get(_to, {}).values():
            offsets.append((nxt[_id] if _id < len(nxt) else nxt[0], lane.length))
        for a, n in self._prev.get(_from, []):
            prev_lanes = net.graph[a][_from]
            pl = prev_lanes[_id] if _id < n else prev_lanes[0]
            offsets.append((pl, -pl.length))
        return offsets

    def _candidates(self, vehicle, offsets) -> list[tuple[object, float]]:
        """Every other vehicle within 150 m that is on one of ``offsets``' lanes, in the
        road's order, with its coordinate on the first of them it is on plus that lane's
        offset; from the lane index while the road acts, else by the scan."""
        if not self._occupancy.frozen:
            return self._scan(vehicle, offsets)
        seen: dict[int, tuple[object, float]] = {}
        for search_lane, off in offsets:
            for i, v, s_v in self._occupancy.on(search_lane):
                if i not in seen:
                    seen[i] = (v, s_v + off)
        px, py = vehicle.position
        out = []
        for i in sorted(seen):
            v, s_v = seen[i]
            dx, dy = v.position[0] - px, v.position[1] - py
            if v is not vehicle and dx * dx + dy * dy <= NEIGHBOUR_RANGE_2:
                out.append((v, s_v))
        return out

    def _scan(self, vehicle, offsets) -> list[tuple[object, float]]:
        """The search without the index (outside :meth:`act`): every other vehicle within
        150 m, on the first of ``offsets``' lanes it is on, with its offset coordinate."""
        out = []
        px, py = vehicle.position
        for v in self.vehicles:
            if v is vehicle:
                continue
            dx, dy = v.position[0] - px, v.position[1] - py
            if dx * dx + dy * dy > NEIGHBOUR_RANGE_2:
                continue
            for search_lane, off in offsets:
                s_v, lat_v = search_lane.local_coordinates(v.position)
                if search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                    out.append((v, s_v + off))
                    break
        return out


class _GridLaneMixin:
    """Lane lookup through the road's LaneGrid; speed never goes negative (no reversing)."""

    def on_state_update(self) -> None:  # type: ignore[override]
        road = self.road  # type: ignore[attr-defined]
        if road:
            self.lane_index = road.grid.closest(self.position, self.heading)  # type: ignore[attr-defined]
            self.lane = road.network.get_lane(self.lane_index)  # type: ignore[attr-defined]


class EgoVehicle(_GridLaneMixin, Vehicle):
    """The ego car: a kinematic bicycle driven by (acceleration, steering) from our action."""

    MAX_SPEED = 40.0

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class BackgroundVehicle(_GridLaneMixin, IDMVehicle):
    """IDM/MOBIL traffic that obeys traffic lights and yields at roundabout entries."""

    STOP_BUFFER = 1.5
    """Distance short of the stop line where the front bumper stops [m]."""
    YIELD_GAP_S = 2.5
    """Critical time gap for entering a roundabout [s]."""
    YIELD_SETBACK = 6.0
    """Where entering cars wait: front bumper this far short of the ring centre line [m]."""

    def act(self, action=None) -> None:  # type: ignore[override]
        if self.crashed:
            return
        super().act()
        road: TrafficRoad = self.road  # type: ignore[assignment]
        key = self.lane_index[:2]
        lane = self.lane
        lon = lane.local_coordinates(self.position)[0]
        gap = None
        light = road.light_state(key)
        if light in ("red", "yellow"):
            d = lane.length - lon - self.LENGTH / 2 - self.STOP_BUFFER
            can_stop = d > self.speed**2 / (2 * 4.0) - 0.5
            if light == "red" and d > -1.0 or light == "yellow" and can_stop:
                gap = max(d, 0.1)
        yp = road.yield_of.get(key)
        if yp is not None and self.speed < 12:
            d = lane.length - lon - self.LENGTH / 2 - self.YIELD_SETBACK
            if d > -0.5 and ring_busy(road, yp, self, RING_CAPACITY):
                gap = max(d, 0.1) if gap is None else min(gap, max(d, 0.1))
        if gap is not None:
            a_stop = self._idm_to_stopped(gap)
            self.action["acceleration"] = float(
                np.clip(min(self.action["acceleration"], a_stop), -self.ACC_MAX, self.ACC_MAX)
            )

    def follow_road(self) -> None:
        """At the end of a lane with no route left, pick a random next road (highway-env picks
        the geometrically closest one, which keeps roundabout traffic circulating forever)."""
        net = self.road.network
        if not self.route and net.get_lane(self.target_lane_index).after_end(self.position):
            nxt = list(net.graph.get(self.target_lane_index[1], {}).keys())
            if nxt:
                choice = nxt[int(self.road.np_random.randint(len(nxt)))]
                self.route = [self.target_lane_index, (self.target_lane_index[1], choice, None)]
        super().follow_road()

    def _idm_to_stopped(self, gap: float) -> float:
        v = max(self.speed, 0.0)
        v0 = max(self.target_speed, 1.0)
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        s_star = 2.0 + v * 1.0 + v * v / (2 * math.sqrt(ab))
        return self.COMFORT_ACC_MAX * (1 - (v / v0) ** self.DELTA - (s_star / gap) ** 2)

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


RING_CAPACITY = 5
"""Entering traffic waits while this many vehicles circulate (a 126 m ring holds about 5 cars
at IDM gaps; letting more in gridlocks it)."""
STUCK_TIME = 30.0
"""A background vehicle stopped this long, and not at a red light, is removed [s]."""


def ring_busy(road: TrafficRoad, yp: YieldPoint, me: Vehicle | None, capacity: int = 0) -> bool:
    """Whether a vehicle on the ring will reach the merge point within the critical gap, or the
    ring just downstream of it is queued (entering would block the circulating traffic)."""
    mp = yp.merge_point
    if capacity > 0:
        on_ring = sum(1 for v in road.vehicles if v is not me and v.lane_index[:2] in yp.ring)
        if on_ring >= capacity:
            return True
    for v in road.vehicles:
        if v is me:
            continue
        key = v.lane_index[:2]
        if key in yp.circle_downstream:
            if float(np.linalg.norm(v.position - mp)) < 12.0:
                return True
            continue
        if key not in yp.circle_upstream:
            continue
        d = float(np.linalg.norm(v.position - mp))
        if d < 6.0 or d < BackgroundVehicle.YIELD_GAP_S * max(v.speed, 3.0):
            # Only vehicles still upstream of the merge point count.
            lane = v.lane
            lon = lane.local_coordinates(v.position)[0]
            if v.lane_index[:2] == yp.circle_upstream[-1] or lon < lane.length:
                return True
    return False


class TrafficManager:
    """Keeps background traffic around the ego: seeds it at reset, removes vehicles that fall far
    behind, leave the network or crash, and refills from network sources and far lanes.

    ``density`` is vehicles per km per lane on highway roads (urban roads get 60 %);
    ``max_vehicles`` caps the count (the benchmark fixes it at 10/30/50).
    """

    RADIUS = 220.0
    """Traffic is kept within this distance of the ego [m]."""
    MIN_SPAWN_DIST = 70.0
    """New vehicles appear at least this far from the ego (out of the near camera range) [m]."""

    def __init__(
        self,
        road: TrafficRoad,
        rng: np.random.Generator,
        density: float,
        max_vehicles: int = 40,
        urban_factor: float = 0.4,
        radius: float = 220.0,
    ) -> None:
        self.RADIUS = radius
        self.road = road
        self.rng = rng
        self.density = density
        self.max_vehicles = max_vehicles
        self.urban_factor = urban_factor
        self._lanes = road.grid.lanes
        self._next_id = 0
        self.update_dt = 1.0
        """Seconds between update() calls (set by the world)."""

    def _lane_density(self, road_key: tuple[str, str]) -> float:
        kind = self.road.builder.road_kind[road_key]
        f = 1.0 if kind == "highway" else self.urban_factor
        return self.density * f / 1000.0

    def background(self) -> list[Vehicle]:
        return [v for v in self.road.vehicles if isinstance(v, BackgroundVehicle)]

    def _free(self, lane, lon: float, min_gap: float = 10.0) -> bool:
        """No vehicle within ``min_gap`` along ``lane`` (nor overlapping it anywhere else)."""
        pos = lane.position(lon, 0.0)
        for v in self.road.vehicles:
            d = v.position - pos
            if d @ d > min_gap * min_gap:
                continue
            lon_v, lat_v = lane.local_coordinates(v.position)
            if abs(lat_v) < 3.0 or np.linalg.norm(d) < 6.0:
                return False
        return True

    def spawn_at(
        self, idx: tuple[str, str, int], lon: float, speed: float = 0.0
    ) -> BackgroundVehicle:
        """Place a background vehicle at ``lon`` on lane ``idx`` (for scripted scenes and tests).
        It drives on under IDM like any other."""
        v = self._spawn(idx, lon, speed, check_free=False)
        assert v is not None
        v.hil_id = self._next_id  # type: ignore[attr-defined]
        return v

    def _spawn(
        self,
        idx: tuple[str, str, int],
        lon: float,
        speed: float | None = None,
        check_free: bool = True,
    ) -> BackgroundVehicle | None:
        lane = self.road.network.get_lane(idx)
        pos = lane.position(lon, 0.0)
        if check_free and not self._free(lane, lon):
            return None
        limit = lane.speed_limit
        target = float(limit * self.rng.uniform(0.75, 1.0))
        v = BackgroundVehicle(
            self.road,
            pos,
            heading=lane.heading_at(lon),
            speed=float(speed if speed is not None else target * self.rng.uniform(0.7, 1.0)),
            target_lane_index=idx,
            target_speed=target,
        )
        v.lane_index, v.lane = idx, lane
        # A random onward route, so junction traffic spreads over all exits.
        dest = self._random_destination(idx)
        if dest is not None:
            v.plan_route_to(dest)
        v.randomize_behavior()
        self.road.vehicles.append(v)
        self._next_id += 1
        return v

    def _random_destination(self, idx: tuple[str, str, int]) -> str | None:
        graph = self.road.network.graph
        node = idx[1]
        for _ in range(int(self.rng.integers(1, 5))):
            nxt = list(graph.get(node, {}).keys())
            if not nxt:
                break
            node = str(nxt[int(self.rng.integers(len(nxt)))])
        return node if node != idx[1] else None

    def populate(self, ego_pos: np.ndarray, ego_lane_key: tuple[str, str]) -> None:
        """Seed traffic on every lane within RADIUS of the ego, Poisson-spaced by density."""
        candidates: list[tuple[float, tuple[str, str, int], float]] = []
        for idx, lane in self._lanes:
            rate = self._lane_density(idx[:2])
            if rate <= 0:
                continue
            lon = float(self.rng.exponential(1.0 / rate))
            while lon < lane.length:
                pos = lane.position(lon, 0.0)
                d = float(np.linalg.norm(pos - ego_pos))
                if 20.0 < d < self.RADIUS and not (idx[:2] == ego_lane_key and d < 30.0):
                    candidates.append((float(self.rng.random()), idx, lon))
                lon += float(self.rng.exponential(1.0 / rate)) + 8.0
        candidates.sort()
        for _, idx, lon in candidates:
            if len(self.background()) >= self.max_vehicles:
                break
            self._spawn(idx, lon)

    def update(self, ego: Vehicle, keep: Callable[[Vehicle], bool] | None = None) -> None:
        """Despawn far, finished or crashed traffic and refill toward the target count."""
        ego_pos = ego.position
        kept = []
        for v in self.road.vehicles:
            if v is ego or not isinstance(v, BackgroundVehicle):
                kept.append(v)
                continue
            far = np.linalg.norm(v.position - ego_pos) > self.RADIUS + 30.0
            lane = v.lane
            lon, lat = lane.local_coordinates(v.position)
            off_end = lon > lane.length + 2.0 and not self.road.network.graph.get(v.lane_index[1])
            lost = abs(lat) > 6.0
            stopped = getattr(v, "stopped_for", 0.0)
            v.stopped_for = stopped + self.update_dt if v.speed < 0.1 else 0.0  # type: ignore[attr-defined]
            at_red = self.road.light_state(v.lane_index[:2]) in ("red", "yellow")
            stuck = v.stopped_for > STUCK_TIME and not at_red  # type: ignore[attr-defined]
            if far or off_end or lost or v.crashed or stuck:
                continue
            kept.append(v)
        self.road.vehicles = kept
        # Refill: sample lanes within RADIUS but beyond MIN_SPAWN_DIST.
        target = self._target_count(ego_pos)
        tries = 0
        while len(self.background()) < target and tries < 6:
            tries += 1
            idx, lane = self._lanes[int(self.rng.integers(len(self._lanes)))]
            if self._lane_density(idx[:2]) <= 0:
                continue
            lon = float(self.rng.uniform(0.0, lane.length))
            d = float(np.linalg.norm(lane.position(lon, 0.0) - ego_pos))
            if self.MIN_SPAWN_DIST < d < self.RADIUS:
                self._spawn(idx, lon)

    def _target_count(self, ego_pos: np.ndarray) -> int:
        total = 0.0
        for idx, lane in self._lanes:
            mid = lane.position(lane.length / 2, 0.0)
            if np.linalg.norm(mid - ego_pos) < self.RADIUS:
                total += self._lane_density(idx[:2]) * lane.length
        return int(min(self.max_vehicles, round(total)))
