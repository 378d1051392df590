"""The takeover trigger T (eq. 3): its formula, and when it rises."""

import math
from dataclasses import replace

import numpy as np
import pytest

from sim.agents import make_agent
from sim.agents.controller import CommandController
from sim.hil import trigger
from sim.road import plan
from sim.world.control import Action
from sim.world.core import World, observe
from tests.sim.helpers import EMPTY, place_ego, route_of


def test_formula_against_direct_evaluation():
    v = trigger.compute(
        d_min=50.0, d=2.5, e_path=-1.5, speed=8.0, heading_error=0.3, desired_speed=10.0
    )
    s = np.array([8.0 * math.cos(0.3), 8.0 * math.sin(0.3), 5.0])
    sh = np.array([10.0, 0.0, 5.0])
    cos = s @ sh / np.linalg.norm(s) / np.linalg.norm(sh)
    # Clearances are clipped to the 4 m safety gap and counted in metres.
    expected = 0.2 * (4 - 2.5) / 1.0 + 0.4 * 1.5 / 2 + 0.4 * (1 - cos)
    assert pytest.approx(expected) == v.T
    assert pytest.approx(v.obstacle + v.path + v.state) == v.T


def test_an_imminent_collision_alone_crosses_the_threshold():
    # The desired trajectory keeps its standstill gap; the current one makes contact.
    v = trigger.compute(plan.DESIRED_GAP, 0.0, 0.0, 10.0, 0.0, 10.0)
    assert v.path == 0 and v.state == pytest.approx(0.0, abs=1e-12)
    assert v.obstacle > trigger.DEFAULT_THRESHOLD


def test_no_obstacle_and_on_plan_gives_zero():
    v = trigger.compute(math.inf, math.inf, 0.0, 10.0, 0.0, 10.0)
    assert pytest.approx(0.0, abs=1e-12) == v.T
    # Stopped where the plan says 10 m/s: only the state term.
    v = trigger.compute(math.inf, math.inf, 0.0, 0.0, 0.0, 10.0)
    assert v.obstacle == 0 and v.path == 0 and v.state > 0.2


def test_threshold_is_validated():
    with pytest.raises(ValueError):
        trigger.TakeoverTrigger(0.0)
    assert trigger.TakeoverTrigger(0.5).fires(trigger.TriggerValue(0.6, 0, 0, 0))


def _stopped_car_scene(on_plan: bool) -> World:
    """Highway (a 180 m tiny route), no traffic, a stopped car 70-90 m ahead in the ego's lane. ``on_plan``: the
    ego is on the planned lane (past the route's first lane change) and the car is on it too;
    otherwise the ego starts in lane 0, the plan changes lanes at once, and the car is in lane
    0, off the plan."""
    r = route_of("highway")
    w = World(r, config=EMPTY)
    if on_plan:
        lane_idx, dist = r.legs[1].lane, 90.0
        place_ego(w, lane_idx, 10.0, speed=12.0)
        w.step(Action(0.0, 0.3, 0.0))
    else:
        lane_idx, dist = r.legs[0].lane, 70.0
        assert r.legs[1].lane[2] != lane_idx[2], "the plan must leave lane 0"
    lon = w.road.network.get_lane(lane_idx).local_coordinates(w.ego.position)[0]
    parked = w.traffic.spawn_at(lane_idx, lon + dist, speed=0.0)
    parked.target_speed = 0.0
    return w


def _drive_greedy(w: World, supervisor=None, frames: int = 400):
    ag = make_agent("greedy")
    ag.reset(w.route)
    if supervisor is not None:
        supervisor.reset(w.route)
    Ts, ivs, crash = [], [], None
    while not w.done and w.frame < frames:
        o = observe(w, privileged=True)
        tv = trigger.from_plan(o.plan, w.ego.speed)
        Ts.append(tv)
        a = ag.act(replace(o, privileged=None))
        iv = supervisor.step(o, a, tv) if supervisor is not None else None
        ivs.append(iv)
        info = w.step(iv.action if iv is not None else a)
        if any(i.type == "collision_vehicle" for i in info.new_infractions):
            crash = len(Ts)
            break
    return Ts, ivs, crash


@pytest.mark.parametrize("on_plan", [True, False], ids=["on-plan", "off-plan"])
def test_T_crosses_at_least_a_second_before_greedy_hits_a_stopped_car(on_plan):
    w = _stopped_car_scene(on_plan)
    Ts, _, crash = _drive_greedy(w)
    assert crash is not None, "greedy should hit the stopped car"
    T = np.array([t.T for t in Ts])
    first = int(np.argmax(T > trigger.DEFAULT_THRESHOLD))
    assert T[first] > trigger.DEFAULT_THRESHOLD
    assert crash - first >= 15, f"first crossing only {crash - first} frames before impact"
    # It crosses because of the obstacle term: the collision, not the lane change; on the plan
    # the obstacle term alone goes over the threshold before impact.
    if on_plan:
        assert Ts[first].obstacle >= 0.9 * Ts[first].T
        assert max(t.obstacle for t in Ts[first:crash]) > trigger.DEFAULT_THRESHOLD
    if on_plan:  # far away, on the plan, it is quiet: it warns of this car, not of driving
        assert T[0] < trigger.DEFAULT_THRESHOLD / 2 and crash - first <= 5 * 15


@pytest.mark.parametrize("on_plan", [True, False], ids=["on-plan", "off-plan"])
def test_the_simulated_supervisor_rescues_greedy_from_a_stopped_car(on_plan):
    from sim.hil.supervisors import make_supervisor

    w = _stopped_car_scene(on_plan)
    Ts, ivs, crash = _drive_greedy(w, make_supervisor("experienced"), frames=450)
    assert crash is None, "the supervisor let greedy crash"
    assert any(iv is not None for iv in ivs)
    assert w.score.infractions == [] or all(
        i.type != "collision_vehicle" for i in w.score.infractions
    )


def test_T_rises_on_a_missed_turn():
    r = route_of("intersection")
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)  # no command: it goes straight where the plan turns
    ctrl.obey_lights = False
    Ts = []
    while not w.done and w.frame < 400:
        o = observe(w)
        Ts.append(trigger.from_plan(o.plan, w.ego.speed).T)
        m = o.motion
        w.step(ctrl.drive(m.x, m.y, m.heading, m.speed, o.perception))
    assert w.score.failure == "route_deviation"
    assert max(Ts) > 2 * trigger.DEFAULT_THRESHOLD
    first = next(i for i, t in enumerate(Ts) if t > trigger.DEFAULT_THRESHOLD)
    assert first < len(Ts) - 15  # it fired at least a second before the route ended


@pytest.mark.parametrize("rid", ["tiny-00", "tiny-05", "short-02"])
def test_T_stays_low_under_the_expert(rid):
    w = World(rid)
    ag = make_agent("expert")
    ag.reset(w.route)
    Ts = []
    while not w.done:
        o = observe(w, privileged=True)
        Ts.append(trigger.from_plan(o.plan, w.ego.speed).T)
        w.step(ag.act(o))
    Ts = np.array(Ts)
    assert np.percentile(Ts, 95) < trigger.DEFAULT_THRESHOLD / 2
    assert (Ts > trigger.DEFAULT_THRESHOLD).mean() < 0.02
