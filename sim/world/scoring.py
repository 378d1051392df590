"""Route scoring exactly as the CARLA leaderboard 1.0 (``leaderboard/utils/statistics_manager.py``).

* **RC** (route completion): percentage of the route distance completed, frozen when the route
  ends early. It becomes 100 only when more than 99 % is done *and* the ego is within 10 m of the
  goal (``RouteCompletionTest``: ``PERCENTAGE_THRESHOLD = 99``, ``DISTANCE_THRESHOLD = 10``).
* **IS** (infraction score): the product of one penalty per infraction: collision with a
  vehicle x0.60, with static layout x0.65, red-light run x0.70 (stop sign x0.80 and pedestrian
  x0.50 exist in the table, but our worlds have neither stop signs nor pedestrians). Driving
  outside the route lanes multiplies IS by ``1 - outside_%/100``, the percentage being the
  distance driven off-road or in the wrong direction over the route length
  (``OutsideRouteLanesTest``), applied once at the end.
* Route deviation (> 30 m from the route), agent blocked and route timeout end the route
  without a multiplier. CARLA's blocked test uses 180 s below 0.1 m/s; our routes are about a
  tenth of LangAuto's length, so we scale it to **60 s**.
* **DS** = RC x IS per route; suite figures are means of per-route values per group.

Physical consequences (ours, since highway-env has no physics engine): a vehicle collision
stops the ego and removes the other car from the road (it "pulls over"), so one crash is one
infraction; leaving the road by more than :data:`LAYOUT_MARGIN` hits the kerb or barrier, which
is a static collision that also stops the ego. Both are re-armed once the ego is clear again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

PENALTY = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_layout": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
}
"""Leaderboard 1.0 penalty coefficients."""
ROUTE_COMPLETION_THRESHOLD = 99.0
GOAL_DISTANCE = 10.0
DEVIATION_DISTANCE = 30.0
BLOCKED_SPEED = 0.1
BLOCKED_TIME = 60.0
LAYOUT_MARGIN = 2.0
"""Distance of the ego's centre beyond the lane edge at which it hits the kerb/barrier [m]."""


@dataclass(frozen=True)
class Infraction:
    """One logged infraction."""

    frame: int
    """Control step at which it happened."""
    time: float
    """Simulation time [s]."""
    type: str
    """collision_vehicle | collision_layout | red_light | outside_route_lanes | route_deviation |
    agent_blocked | route_timeout."""
    x: float
    """World position of the ego [m]."""
    y: float
    detail: str = ""


@dataclass
class RouteScore:
    """The running score of one route."""

    route_length: float
    rc_progress: float = 0.0
    """Max route progress [m]."""
    completed: bool = False
    failure: str | None = None
    outside_distance: float = 0.0
    """Distance driven outside the route lanes [m]."""
    infractions: list[Infraction] = field(default_factory=list)

    @property
    def rc(self) -> float:
        """Route completion [%]."""
        if self.completed:
            return 100.0
        return float(min(100.0, 100.0 * self.rc_progress / max(self.route_length, 1e-6)))

    @property
    def outside_percentage(self) -> float:
        return float(min(100.0, 100.0 * self.outside_distance / max(self.route_length, 1e-6)))

    @property
    def infraction_score(self) -> float:
        """IS: product of penalties, then the outside-lanes factor."""
        p = 1.0
        for inf in self.infractions:
            p *= PENALTY.get(inf.type, 1.0)
        if self.outside_distance > 0:
            p *= 1.0 - self.outside_percentage / 100.0
        return float(p)

    @property
    def ds(self) -> float:
        """DS = RC x IS (the leaderboard's ``score_composed``, clipped at 0)."""
        return float(max(self.rc * self.infraction_score, 0.0))

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for inf in self.infractions:
            out[inf.type] = out.get(inf.type, 0) + 1
        return out

    def to_dict(self) -> dict:
        return {
            "ds": round(self.ds, 3),
            "rc": round(self.rc, 3),
            "is": round(self.infraction_score, 4),
            "completed": self.completed,
            "failure": self.failure,
            "outside_lanes_pct": round(self.outside_percentage, 3),
            "infractions": [asdict(i) for i in self.infractions],
        }


class Scorer:
    """Updates a :class:`RouteScore` from the world's per-step facts."""

    def __init__(self, route_length: float, time_limit: float) -> None:
        self.score = RouteScore(route_length)
        self.time_limit = time_limit
        self._stopped_since: float | None = None

    @property
    def done(self) -> bool:
        return self.score.completed or self.score.failure is not None

    def add(self, frame: int, t: float, kind: str, x: float, y: float, detail: str = "") -> None:
        self.score.infractions.append(
            Infraction(frame, round(t, 3), kind, round(x, 2), round(y, 2), detail)
        )

    def update(
        self,
        frame: int,
        t: float,
        x: float,
        y: float,
        speed: float,
        progress: float,
        lateral: float,
        dist_to_goal: float,
        moved: float,
        outside_lanes: bool,
    ) -> None:
        """Advance route completion and the terminal tests by one step."""
        if self.done:
            return
        s = self.score
        s.rc_progress = max(s.rc_progress, min(progress, s.route_length))
        if outside_lanes:
            s.outside_distance += moved
        if s.rc > ROUTE_COMPLETION_THRESHOLD and dist_to_goal < GOAL_DISTANCE:
            s.completed = True
            return
        if abs(lateral) > DEVIATION_DISTANCE:
            s.failure = "route_deviation"
            self.add(frame, t, "route_deviation", x, y, f"{abs(lateral):.1f} m from the route")
            return
        if speed < BLOCKED_SPEED:
            if self._stopped_since is None:
                self._stopped_since = t
            elif t - self._stopped_since >= BLOCKED_TIME:
                s.failure = "agent_blocked"
                self.add(
                    frame,
                    t,
                    "agent_blocked",
                    x,
                    y,
                    f"below {BLOCKED_SPEED} m/s for {BLOCKED_TIME:.0f} s",
                )
                return
        else:
            self._stopped_since = None
        if t >= self.time_limit - 1e-9:
            s.failure = "route_timeout"
            self.add(frame, t, "route_timeout", x, y, f"time limit {self.time_limit:.1f} s")
