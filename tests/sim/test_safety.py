"""The expert's safety layer (sim.agents.expert.safety_brake), which also backs a simulated
supervisor's manual control: it brakes for a vehicle on the current trajectory that the plan's
corridor does not see, and leaves the action alone when nothing is close."""

import math

import pytest

from sim.agents.expert import safety_brake, stopping_need, trajectory_leader
from sim.world.control import Action
from sim.world.core import World
from tests.sim.helpers import EMPTY, place_ego, route_of


def _scene(gap: float, speed: float) -> World:
    """Highway, no traffic; the ego in lane 0 (the plan leaves it at once) at ``speed``, and a
    stopped car ``gap`` metres (bumper to bumper) ahead in lane 0: off the plan."""
    r = route_of("highway")
    w = World(r, config=EMPTY)
    lane_idx = r.legs[0].lane
    place_ego(w, lane_idx, 20.0, speed=speed)
    w.step(Action(0.0, 0.0, 0.0))
    lon = w.road.network.get_lane(lane_idx).local_coordinates(w.ego.position)[0]
    parked = w.traffic.spawn_at(lane_idx, lon + gap + 5.0, speed=0.0)
    parked.target_speed = 0.0
    w.ego.speed = speed
    return w


def test_stopping_need_is_kinematics():
    need, ttc = stopping_need(21.5, 10.0)  # 10 m/s closing, 20 m to the stop margin
    assert need == pytest.approx(100 / 40) and ttc == pytest.approx(2.15)
    assert stopping_need(None, 5.0) == (0.0, math.inf) and stopping_need(10.0, -1.0)[0] == 0.0


def test_it_brakes_fully_for_a_car_on_the_current_trajectory():
    w = _scene(gap=14.0, speed=14.0)
    gap, closing = trajectory_leader(w)
    assert gap == pytest.approx(14.0, abs=1.5) and closing == pytest.approx(14.0, abs=0.5)
    a = safety_brake(w, Action(0.1, 1.0, 0.0), (None, 0.0))  # the plan corridor sees nothing
    assert a == Action(0.1, 0.0, 1.0)


def test_it_cuts_the_throttle_and_brakes_enough_further_out():
    w = _scene(gap=45.0, speed=14.0)
    a = safety_brake(w, Action(0.0, 0.6, 0.0), (None, 0.0))
    need, _ = stopping_need(*trajectory_leader(w))
    assert 1.5 < need < 5.0
    assert a.throttle == 0.0 and a.brake * 8.0 >= need  # at least the deceleration needed


def test_it_leaves_the_action_alone_when_nothing_is_close():
    w = _scene(gap=55.0, speed=6.0)
    a = Action(0.05, 0.4, 0.0)
    assert safety_brake(w, a, (None, 0.0)) == a
    # A leader on the plan that the ego is not closing on changes nothing either.
    assert safety_brake(w, a, (20.0, 10.0)) == a


def test_no_throttle_at_a_standstill_touching_a_car_whatever_the_heading():
    """Issue "learn": a supervisor stopped off the plan, steering at full lock toward it,
    crept into the car in front: the current trajectory's leader came and went with the
    heading, and a gap of exactly 0 read as "no leader". At a crawl, a car just in front, even
    off the trajectory, allows no throttle."""
    from sim.agents.expert import front_gap

    w = _scene(gap=0.5, speed=0.0)
    w.ego.heading += 0.45  # the nose turned away: the car is beside the trajectory now
    assert trajectory_leader(w)[0] is None  # what the layer looked at before
    assert front_gap(w) == pytest.approx(0.5, abs=1.0)
    a = safety_brake(w, Action(1.0, 0.6, 0.0), (None, 0.0))
    assert a.throttle == 0.0 and a.brake == 1.0
    b = safety_brake(w, Action(1.0, 0.6, 0.0), (0.0, 0.0))  # touching the plan's leader
    assert b.throttle == 0.0
    far = _scene(gap=12.0, speed=0.0)
    assert safety_brake(far, Action(0.0, 0.6, 0.0), (None, 0.0)).throttle == 0.6
