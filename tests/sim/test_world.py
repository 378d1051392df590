"""The world: stepping, lights and traffic that obeys them, infractions, plan quantities."""

import math

import numpy as np
import pytest

from sim.vocab import MOTION_FIELDS
from sim.world.control import Action
from sim.world.core import World, WorldConfig, observe
from tests.sim.helpers import EMPTY, place_ego, route_of


def _route(kind: str, group: str = "tiny"):
    return route_of(kind, (group,))


def _place_ego(w, lane_index, lon, speed=0.0):
    place_ego(w, lane_index, lon, speed)


def test_light_phases_cycle_and_serve_one_arm_at_a_time():
    r = _route("intersection")
    inter = r.builder.intersections[0]
    for t in np.arange(0, inter.cycle_s, 0.25):
        states = [inter.state(ap, t) for ap in inter.approaches]
        assert sum(s != "red" for s in states) <= 1
    seen = {inter.state(inter.approaches[0], t) for t in np.arange(0, inter.cycle_s, 0.25)}
    assert seen == {"green", "yellow", "red"}


def test_background_traffic_stops_at_red_light():
    r = _route("intersection")
    w = World(r, config=EMPTY)
    approach = r.legs[0].lane
    inter = w.road.light_of[approach[:2]]
    # Start at a time when this approach has just turned red, far enough into the red phase.
    t0 = next(
        t
        for t in np.arange(0, 80, 0.1)
        if inter.state(approach[:2], t) == "red" and inter.state(approach[:2], t - 0.1) == "yellow"
    )
    w.time = w.road.time = float(t0)
    lane = w.road.network.get_lane(approach)
    car = w.traffic.spawn_at(approach, 5.0, speed=10.0)
    _place_ego(w, r.legs[-1].lane, 30.0)  # park the ego out of the way, past the junction
    red_until = next(
        t for t in np.arange(t0, t0 + 80, 0.1) if inter.state(approach[:2], t) == "green"
    )
    while w.time < red_until - 0.2:
        w.ego.speed = 0.0
        w.step(Action(0.0, 0.0, 1.0))
    lon = lane.local_coordinates(car.position)[0]
    assert car.speed < 0.5
    assert lane.length - 8.0 < lon + car.LENGTH / 2 <= lane.length + 0.5, (
        "not waiting at the stop line"
    )
    # ... and drives on when it turns green.
    for _ in range(90):
        w.step(Action(0.0, 0.0, 1.0))
    assert car.speed > 2.0


def test_running_a_red_light_is_an_infraction():
    r = _route("intersection")
    w = World(r, config=EMPTY)
    approach = r.legs[0].lane
    lane = w.road.network.get_lane(approach)
    inter = w.road.light_of[approach[:2]]
    t_red = next(
        t
        for t in np.arange(0, 80, 0.1)
        if all(inter.state(approach[:2], t + k) == "red" for k in np.arange(0, 4, 0.5))
    )
    w.time = w.road.time = float(t_red)
    _place_ego(w, approach, lane.length - 15.0, speed=8.0)
    for _ in range(45):
        w.step(Action(0.0, 0.3, 0.0))
    kinds = [i.type for i in w.score.infractions]
    assert kinds.count("red_light") == 1
    assert w.score.infraction_score == pytest.approx(0.7)


def test_green_light_is_no_infraction():
    r = _route("intersection")
    w = World(r, config=EMPTY)
    approach = r.legs[0].lane
    lane = w.road.network.get_lane(approach)
    inter = w.road.light_of[approach[:2]]
    t_g = next(
        t
        for t in np.arange(0, 80, 0.1)
        if inter.state(approach[:2], t) == "green" and inter.state(approach[:2], t - 0.1) != "green"
    )
    w.time = w.road.time = float(t_g)
    _place_ego(w, approach, lane.length - 10.0, speed=8.0)
    for _ in range(30):
        w.step(Action(0.0, 0.3, 0.0))
    assert "red_light" not in [i.type for i in w.score.infractions]


def test_rear_ending_a_car_is_one_vehicle_collision():
    r = _route("highway")
    w = World(r, config=EMPTY)
    lane_idx = r.legs[0].lane
    _place_ego(w, lane_idx, 5.0, speed=15.0)
    w.traffic.spawn_at(lane_idx, 30.0, speed=0.0).target_speed = 0.0
    speed_after_crash = None
    for _ in range(60):
        info = w.step(Action(0.0, 0.5, 0.0))
        if info.new_infractions:
            speed_after_crash = w.ego.speed
    kinds = [i.type for i in w.score.infractions]
    assert kinds.count("collision_vehicle") == 1
    assert w.score.infraction_score == pytest.approx(0.6)
    assert speed_after_crash == 0.0  # the crash stopped the ego


def test_driving_off_the_road_is_a_layout_collision_and_counts_outside_lanes():
    r = _route("highway")
    w = World(r, config=EMPTY)
    _place_ego(w, (*r.legs[0].lane[:2], 2), 5.0, speed=10.0)
    for _ in range(40):
        w.step(Action(1.0 if w.frame < 8 else 0.0, 0.2, 0.0))
    kinds = [i.type for i in w.score.infractions]
    assert kinds.count("collision_layout") == 1
    assert w.score.outside_distance > 0


def test_plan_quantities_track_the_route():
    w = World("tiny-01")
    q0 = w.plan_q
    assert abs(q0.e_path) < 0.5 and abs(q0.heading_error) < 0.05
    assert q0.desired_speed > 0
    x0 = w.motion.s
    for _ in range(30):
        w.step(Action(0.0, 0.5, 0.0))
    assert w.motion.s > x0 + 10
    assert w.motion_array().shape == (w.config.history, len(MOTION_FIELDS))
    # Clearances over the 4 s horizon: a car stopped 30 m ahead on the path. Coasting toward it
    # at ~8 m/s the current trajectory reaches it; the desired one stops 4 m behind it.
    w2 = World("tiny-01", config=EMPTY)
    lane_idx = w2.route.legs[0].lane
    lon = w2.road.network.get_lane(lane_idx).local_coordinates(w2.ego.position)[0]
    car = w2.traffic.spawn_at(lane_idx, lon + 30.0, speed=0.0)
    car.target_speed = 0.0
    w2.ego.speed = 8.0
    for _ in range(2):  # the second step measures a coasting acceleration, not the jump to 8
        w2.step(Action(0.0, 0.0, 0.0))
    assert w2.plan_q.d == 0.0
    assert 3.0 < w2.plan_q.d_min < 10.0
    # Standing still, nothing closes in: both keep the same clearance (25 m: clipped at 10).
    w3 = World("tiny-01", config=EMPTY)
    w3.traffic.spawn_at(lane_idx, lon + 30.0, speed=0.0).target_speed = 0.0
    w3.ego.speed = 0.0
    w3.step(Action(0.0, 0.0, 1.0))
    assert w3.plan_q.d == w3.plan_q.d_min == 10.0


def test_step_rejects_bad_actions():
    w = World("tiny-00")
    with pytest.raises(TypeError):
        w.step((0.0, 1.0, 0.0))  # type: ignore[arg-type]


def test_world_config_is_validated():
    with pytest.raises(ValueError):
        WorldConfig(control_hz=0)
    with pytest.raises(ValueError):
        WorldConfig(max_vehicles=-1)


@pytest.mark.parametrize("rid", ["tiny-00", "tiny-01", "tiny-02", "tiny-03"])
def test_expert_completes_tiny_routes_cleanly(rid):
    from sim.hil.episode import run_route

    res = run_route(rid, "expert")
    assert res.rc == 100.0 and res.completed
    assert res.infractions == [] and res.ds == 100.0  # cleanly: no collision, no infraction


def test_observation_hides_privileged_state_unless_asked():
    w = World("tiny-00")
    o = observe(w)
    assert o.privileged is None and o.cameras is None
    o2 = observe(w, cameras=True, privileged=True)
    assert o2.privileged is w and o2.cameras is not None
    assert math.isfinite(o.plan.desired_speed)


def test_route_targets_are_the_plan_ahead_in_the_ego_frame():
    """Each target point, rotated back to the world, is the desired path at s + d; a car to
    the right of its path sees the path ahead to its left."""
    from sim.road.routes import get_route
    from sim.vocab import TARGET_DISTANCES

    w = World(get_route("short-01"))
    for _ in range(40):
        w.step(Action(0.15, 0.6, 0.0))  # drift right of the path
    q, m = w.plan_q, w.motion
    assert len(q.targets) == 2 * len(TARGET_DISTANCES)
    c, s = math.cos(m.heading), math.sin(m.heading)
    plan = w.route.plan
    for k, d in enumerate(TARGET_DISTANCES):
        f, r = q.targets[2 * k], q.targets[2 * k + 1]
        p = plan.point(m.s + d)
        assert m.x + f * c - r * s == pytest.approx(p.x, abs=1e-6)
        assert m.y + f * s + r * c == pytest.approx(p.y, abs=1e-6)
        assert math.hypot(f, r) <= d + abs(m.lateral) + 1e-6
    assert m.lateral > 0.3 and q.targets[1] < 0  # right of the path: the path is to the left
