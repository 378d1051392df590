"""The world: one route's network, background traffic, lights, the ego, scoring and the plan
quantities, stepped at a fixed control rate (15 Hz by default).

``World.step(action)`` is pure computation: no I/O, no sleep. Real time is the server's business.

Motion state (:class:`MotionState`, and :data:`MOTION_FIELDS` for its vector form) holds the
ego's speed, route-relative and world position, acceleration, heading, yaw rate and the control
signals it is executing; :attr:`World.motion_history` keeps the last ``history`` of them.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from sim.road.plan import (
    STATIC_SPEED,
    current_trajectory,
    desired_trajectory,
    min_clearance,
    path_leader,
)
from sim.road.routes import BuiltRoute, Instruction, get_route
from sim.vocab import MOTION_FIELDS
from sim.world.control import Action, to_dynamics
from sim.world.scoring import LAYOUT_MARGIN, RouteScore, Scorer
from sim.world.traffic import BackgroundVehicle, EgoVehicle, TrafficManager, TrafficRoad


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class MotionState:
    """The ego's motion state at one control step (see :data:`MOTION_FIELDS` for units)."""

    speed: float
    accel: float
    s: float
    lateral: float
    x: float
    y: float
    heading: float
    heading_error: float
    yaw_rate: float
    steer: float
    throttle: float
    brake: float

    def as_vector(self) -> np.ndarray:
        return np.array([getattr(self, f) for f in MOTION_FIELDS], dtype=np.float32)


YAW_TAU = 0.4
"""Time constant [s] of the yaw rate the current trajectory is predicted with."""


@dataclass(frozen=True)
class PlanQuantities:
    """Route-plan quantities at one step, for the takeover trigger and the agents."""

    s: float
    """Route progress [m]."""
    e_path: float
    """Path-tracking error: signed lateral offset from the desired path [m]."""
    heading_error: float
    """Ego heading minus desired path heading [rad]."""
    desired_x: float
    desired_y: float
    desired_heading: float
    desired_speed: float
    """Desired speed [m/s]: the desired trajectory's speed at the end of the horizon (3 s): the
    plan's profile, slowed for the vehicle ahead on the path and to stop at a red (or stoppable
    yellow) light (``sim.road.plan.desired_trajectory``)."""
    d_min: float
    """Minimum clearance over the 4 s horizon along the *desired* trajectory (the plan's path
    and speed, stopping for traffic and lights) [m], clipped to 10 m (``sim.road.plan``)."""
    d: float
    """Minimum clearance over the horizon along the *current* trajectory (constant yaw rate and
    acceleration) [m], clipped to 10 m; 0 = the present motion runs into something."""
    light_ahead: str | None
    """State of the next traffic light on the route within 80 m, if any."""
    light_distance: float
    """Distance to its stop line [m] (inf if none)."""
    targets: tuple[float, ...] = ()
    """Route target points in the ego frame, ``(forward, right)`` pairs [m] at the arc lengths
    ``sim.vocab.TARGET_DISTANCES`` ahead (:meth:`sim.road.plan.RoutePlan.targets`)."""


@dataclass(frozen=True)
class WorldConfig:
    """World settings. Validated on construction."""

    control_hz: float = 15.0
    """Control and simulation rate [Hz]."""
    max_vehicles: int = 40
    """Cap on background vehicles around the ego."""
    density_scale: float = 1.0
    """Multiplies the route's traffic density (0 = empty roads)."""
    history: int = 10
    """Length of the motion-state history [steps]."""
    traffic_update_every: int = 15
    """Steps between traffic despawn/refill passes."""
    start_speed_fraction: float = 0.6
    """Initial ego speed as a fraction of the desired speed at the start."""
    traffic_radius: float = 220.0
    """Background traffic is kept within this distance of the ego [m]."""

    def __post_init__(self) -> None:
        if not (1.0 <= self.control_hz <= 100.0):
            raise ValueError("control_hz must be in [1, 100]")
        if self.max_vehicles < 0 or self.density_scale < 0:
            raise ValueError("max_vehicles and density_scale must be >= 0")
        if self.traffic_radius < 50.0:
            raise ValueError("traffic_radius must be >= 50 m")
        if self.history < 1 or self.traffic_update_every < 1:
            raise ValueError("history and traffic_update_every must be >= 1")


@dataclass
class StepInfo:
    """What one step produced."""

    frame: int
    time: float
    action: Action
    new_infractions: list = field(default_factory=list)
    done: bool = False


class World:
    """A drivable route. Construct, then ``reset()``, then ``step(action)`` until ``done``."""

    def __init__(
        self, route: BuiltRoute | str, seed: int = 0, config: WorldConfig | None = None
    ) -> None:
        self.route = get_route(route) if isinstance(route, str) else route
        self.config = config or WorldConfig()
        self.seed = int(seed)
        self.dt = 1.0 / self.config.control_hz
        self._renderer = None
        self.reset()

    # -- lifecycle -------------------------------------------------------------------------

    def reset(self) -> None:
        spec = self.route.spec
        # One stream per (route, episode seed): the same seed gives the same traffic and frames.
        seq = [spec.seed, spec.index, {"long": 1, "short": 2, "tiny": 3}[spec.group], self.seed]
        self.rng = np.random.default_rng(seq)
        self.perception_rng = np.random.default_rng([*seq, 7])
        self.road = TrafficRoad(
            self.route.builder, np.random.RandomState(int(self.rng.integers(2**31)))
        )
        plan = self.route.plan
        leg0 = self.route.legs[0]
        lane0 = self.road.network.get_lane(leg0.lane)
        lon = leg0.lon0 + 2.0
        pos = lane0.position(lon, 0.0)
        v0 = self.config.start_speed_fraction * plan.desired_speed(0.0)
        self.ego = EgoVehicle(self.road, pos, heading=lane0.heading_at(lon), speed=v0)
        self.ego.lane_index, self.ego.lane = leg0.lane, lane0
        self.road.vehicles.append(self.ego)
        self.traffic = TrafficManager(
            self.road,
            self.rng,
            density=spec.density * self.config.density_scale,
            max_vehicles=self.config.max_vehicles,
            radius=self.config.traffic_radius,
        )
        self.traffic.update_dt = self.config.traffic_update_every * self.dt
        self.traffic.populate(pos, leg0.lane[:2])
        for i, v in enumerate(self.traffic.background()):
            v.hil_id = i  # type: ignore[attr-defined]
        self.time = 0.0
        self.frame = 0
        self.last_action = Action()
        self.scorer = Scorer(plan.length, self.route.time_limit)
        self._s = plan.locate(pos)[0]
        self._prev_heading = self.ego.heading
        self._prev_speed = self.ego.speed
        self._accel = 0.0
        self._yaw_smooth = 0.0
        self._approach: tuple[tuple[str, str], float] | None = None
        self._layout_armed = True
        self._stop_lines = self._route_stop_lines()
        self.motion_history: deque[MotionState] = deque(maxlen=self.config.history)
        self._update_derived()
        for _ in range(self.config.history - 1):
            self.motion_history.append(self.motion)

    @property
    def done(self) -> bool:
        return self.scorer.done

    @property
    def score(self) -> RouteScore:
        return self.scorer.score

    # -- stepping --------------------------------------------------------------------------

    def step(self, action: Action) -> StepInfo:
        """Advance one control step under ``action``."""
        if not isinstance(action, Action):
            raise TypeError(f"World.step expects an Action, got {type(action).__name__}")
        if self.done:
            return StepInfo(self.frame, self.time, action, [], True)
        n_inf = len(self.score.infractions)
        accel, steering = to_dynamics(action)
        self.ego.act({"acceleration": accel, "steering": steering})
        self.last_action = action
        prev_pos = self.ego.position.copy()
        self.road.act()
        self.road.step(self.dt)
        self.time += self.dt
        self.road.time = self.time
        self.frame += 1
        self._handle_collisions()
        if self.frame % self.config.traffic_update_every == 0:
            self.traffic.update(self.ego)
            for v in self.traffic.background():
                if not hasattr(v, "hil_id"):
                    v.hil_id = int(self.rng.integers(1 << 30))  # type: ignore[attr-defined]
        moved = float(np.linalg.norm(self.ego.position - prev_pos))
        self._check_lights()
        outside = self._check_layout()
        self._update_derived()
        q = self.plan_q
        goal = self.route.plan.points[-1]
        self.scorer.update(
            self.frame,
            self.time,
            float(self.ego.position[0]),
            float(self.ego.position[1]),
            float(self.ego.speed),
            q.s,
            q.e_path,
            float(np.linalg.norm(self.ego.position - goal)),
            moved,
            outside,
        )
        return StepInfo(self.frame, self.time, action, self.score.infractions[n_inf:], self.done)

    def _handle_collisions(self) -> None:
        ego = self.ego
        if not ego.crashed:
            return
        others = [
            v
            for v in self.road.vehicles
            if v is not ego and v.crashed and np.linalg.norm(v.position - ego.position) < 9.0
        ]
        x, y = float(ego.position[0]), float(ego.position[1])
        for o in others or [None]:
            detail = "vehicle"
            if o is not None:
                rel = o.position - ego.position
                c, s_ = math.cos(ego.heading), math.sin(ego.heading)
                fwd, lat = rel[0] * c + rel[1] * s_, -rel[0] * s_ + rel[1] * c
                detail = (
                    f"vehicle {getattr(o, 'hil_id', '?')} at {fwd:+.1f} m ahead, {lat:+.1f} m right, "
                    f"its speed {o.speed:.1f} m/s, ego lane {ego.lane_index}, its lane {o.lane_index}"
                )
            self.scorer.add(self.frame, self.time, "collision_vehicle", x, y, detail)
            if o is not None:
                self.road.vehicles.remove(o)
        ego.crashed = False
        ego.impact = None
        ego.speed = 0.0

    def _check_lights(self) -> None:
        key = self.ego.lane_index[:2]
        lane = self.ego.lane
        if key in self.road.light_of:
            lon = lane.local_coordinates(self.ego.position)[0]
            self._approach = (key, lon)
            if lon >= lane.length:
                self._crossed_stop_line(key)
        elif self._approach is not None:
            self._crossed_stop_line(self._approach[0])

    def _crossed_stop_line(self, key: tuple[str, str]) -> None:
        if self._approach is None:
            return
        lane = self.road.network.get_lane((*key, 0))
        if self._approach[1] > lane.length - 4.0 and self.road.light_state(key) == "red":
            self.scorer.add(
                self.frame,
                self.time,
                "red_light",
                float(self.ego.position[0]),
                float(self.ego.position[1]),
                self.road.light_of[key].name,
            )
        self._approach = None

    def _check_layout(self) -> bool:
        on_road, wrong_way, outside = self.road.grid.lane_status(
            self.ego.position, self.ego.heading
        )
        if outside > LAYOUT_MARGIN:
            if self._layout_armed:
                self.scorer.add(
                    self.frame,
                    self.time,
                    "collision_layout",
                    float(self.ego.position[0]),
                    float(self.ego.position[1]),
                    f"{outside:.1f} m off the road",
                )
                self.ego.speed = 0.0
                self._layout_armed = False
        elif outside < 0.5:
            self._layout_armed = True
        return not on_road or wrong_way

    # -- derived state ---------------------------------------------------------------------

    def _route_stop_lines(self) -> list[tuple[float, tuple[str, str]]]:
        out = []
        plan = self.route.plan
        for i, leg in enumerate(self.route.legs):
            key = leg.lane[:2]
            if key in self.road.light_of:
                lane = self.road.network.get_lane(leg.lane)
                out.append((float(plan.leg_s0[i] + lane.length - leg.lon0), key))
        return out

    def next_light(self, horizon: float = 80.0) -> tuple[str | None, float, tuple[str, str] | None]:
        """State, distance [m] and road of the next traffic light on the route within horizon."""
        for s_stop, key in self._stop_lines:
            d = s_stop - self._s
            if -2.0 < d <= horizon:
                return self.road.light_state(key), d, key
        return None, math.inf, None

    def _update_derived(self) -> None:
        ego, plan = self.ego, self.route.plan
        self._s, lateral = plan.locate(ego.position, self._s)
        p = plan.point(self._s)
        yaw_rate = wrap(ego.heading - self._prev_heading) / self.dt
        self._accel = (ego.speed - self._prev_speed) / self.dt if self.frame > 0 else 0.0
        self._prev_heading, self._prev_speed = ego.heading, ego.speed
        # The current trajectory bends with a low-passed yaw rate (time constant YAW_TAU): per
        # frame steering jitter would swing its end, 60 m out, by metres.
        alpha = min(1.0, self.dt / YAW_TAU) if self.frame > 0 else 1.0
        self._yaw_smooth += alpha * (yaw_rate - self._yaw_smooth)
        v_des = p.speed
        light, d_light, _ = self.next_light()
        stop_at = None
        if light in ("red", "yellow"):
            stop_gap = d_light - 3.0
            can_stop = light == "red" or stop_gap > ego.speed**2 / (2 * 4.0)
            if can_stop:
                v_des = min(v_des, math.sqrt(2 * 2.5 * max(stop_gap, 0.0)))
                stop_at = self._s + d_light
        # Eq. 3's obstacle distances: the minimum clearance over the horizon along the desired
        # trajectory (which stops for traffic and lights) and along the current one (sim/road/plan.py).
        obstacles, velocities = self.obstacle_states(100.0)
        desired = desired_trajectory(
            plan, self._s, ego.speed, v_des, path_leader(plan, self._s, obstacles, velocities),
            stop_at,
        )  # fmt: skip
        current = current_trajectory(
            float(ego.position[0]), float(ego.position[1]), ego.heading, ego.speed,
            self._accel, self._yaw_smooth,
        )  # fmt: skip
        static = ego.speed < STATIC_SPEED  # the same obstacle model for both (sim/road/plan.py)
        d_min = min_clearance(desired[0], desired[1], obstacles, velocities, static=static)
        self.desired_points = desired[0]  # (K, 2) [m]: the dashboard draws the desired path
        d_cur = min_clearance(*current, obstacles, velocities, static=static)
        self.plan_q = PlanQuantities(
            s=self._s,
            e_path=lateral,
            heading_error=wrap(ego.heading - p.heading),
            desired_x=p.x,
            desired_y=p.y,
            desired_heading=p.heading,
            # The desired state's speed is the desired trajectory's at the horizon: it slows
            # for a queue or a red light, so waiting behind traffic is not "too slow".
            desired_speed=float(desired[2][-1]),
            d_min=d_min,
            d=d_cur,
            light_ahead=light,
            light_distance=d_light,
            targets=plan.targets(
                self._s, float(ego.position[0]), float(ego.position[1]), ego.heading
            ),
        )
        a = self.last_action
        self.motion = MotionState(
            speed=float(ego.speed),
            accel=float(self._accel),
            s=float(self._s),
            lateral=float(lateral),
            x=float(ego.position[0]),
            y=float(ego.position[1]),
            heading=float(wrap(ego.heading)),
            heading_error=float(wrap(ego.heading - p.heading)),
            yaw_rate=float(yaw_rate),
            steer=a.steer,
            throttle=a.throttle,
            brake=a.brake,
        )
        self.motion_history.append(self.motion)

    def obstacle_states(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """World centres (N, 2) and velocities (N, 2) [m/s] of background vehicles within
        ``radius`` of the ego."""
        vs = [v for v in self.road.vehicles if v is not self.ego]
        if not vs:
            return np.zeros((0, 2)), np.zeros((0, 2))
        P = np.asarray([v.position for v in vs], dtype=np.float64)
        V = np.asarray([[v.speed * math.cos(v.heading), v.speed * math.sin(v.heading)] for v in vs])
        near = np.sum((P - self.ego.position) ** 2, axis=1) < radius * radius
        return P[near], V[near]

    @property
    def instruction(self) -> Instruction:
        """The latest language instruction issued (by route progress)."""
        cur = self.route.instructions[0]
        prog = self.score.rc_progress
        for ins in self.route.instructions:
            if ins.s <= max(prog, self._s):
                cur = ins
        return cur

    def background(self) -> list[BackgroundVehicle]:
        return self.traffic.background()  # type: ignore[return-value]

    def motion_array(self) -> np.ndarray:
        """The motion history as an array (history, len(MOTION_FIELDS)), oldest first."""
        return np.stack([m.as_vector() for m in self.motion_history])

    # -- cameras ---------------------------------------------------------------------------

    def render(self):  # -> sim.sensors.cameras.CameraFrames
        """Render the three ego cameras (built lazily on first use)."""
        if self._renderer is None:
            from sim.sensors.cameras import CameraRenderer

            self._renderer = CameraRenderer(self.route)
        return self._renderer.render(self)

    def render_birdseye(
        self,
        size: int = 400,
        meters: float = 120.0,
        pose: tuple[float, float, float] | None = None,
        at_time: float | None = None,
    ) -> np.ndarray:
        """The bird's-eye view (``CameraRenderer.birdseye``; ``pose``/``at_time``: a recorded
        frame's ego pose and time, without traffic)."""
        if self._renderer is None:
            from sim.sensors.cameras import CameraRenderer

            self._renderer = CameraRenderer(self.route)
        return self._renderer.birdseye(self, size=size, meters=meters, pose=pose, at_time=at_time)


@dataclass(frozen=True)
class Observation:
    """What an agent sees at one step.

    Non-privileged agents get the three camera views (when rendered), the motion state and
    its history, the current instruction and the route plan (desired path and speed, and the
    plan quantities). Only privileged agents (the expert, simulated supervisors) get
    ``privileged``: the world itself, with every vehicle and light.
    """

    frame: int
    time: float
    cameras: object | None
    """:class:`sim.sensors.cameras.CameraFrames` or None when cameras are off."""
    motion: MotionState
    motion_history: np.ndarray
    """(history, len(MOTION_FIELDS)) float32, oldest first."""
    instruction: Instruction
    plan: PlanQuantities
    route: BuiltRoute
    privileged: World | None = None
    perception: object | None = None
    """:class:`sim.sensors.perception.Perception`: simulated detector output (non-privileged)."""


def observe(
    world: World, cameras: bool = False, privileged: bool = False, perception: bool = True
) -> Observation:
    """Build an observation of ``world`` (rendering cameras only when asked)."""
    from sim.sensors.perception import perceive

    return Observation(
        perception=perceive(world, world.perception_rng) if perception else None,
        frame=world.frame,
        time=world.time,
        cameras=world.render() if cameras else None,
        motion=world.motion,
        motion_history=world.motion_array(),
        instruction=world.instruction,
        plan=world.plan_q,
        route=world.route,
        privileged=world if privileged else None,
    )
