"""The takeover trigger T (eq. 3): its formula, and when it rises."""

import math

import numpy as np
import pytest

from sim import trigger
from sim.agents import make_agent
from sim.agents.controller import CommandController
from sim.world import World, WorldConfig, observe
from tests.sim.helpers import route_of


def test_formula_against_direct_evaluation():
    v = trigger.compute(
        d_min=50.0, d=12.0, e_path=-1.5, speed=8.0, heading_error=0.3, desired_speed=10.0
    )
    s = np.array([8.0 * math.cos(0.3), 8.0 * math.sin(0.3), 5.0])
    sh = np.array([10.0, 0.0, 5.0])
    cos = s @ sh / np.linalg.norm(s) / np.linalg.norm(sh)
    expected = 0.2 * (50 - 12) / 10 + 0.4 * 1.5 / 2 + 0.4 * (1 - cos)
    assert pytest.approx(expected) == v.T
    assert pytest.approx(v.obstacle + v.path + v.state) == v.T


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


def _route(kind):
    return route_of(kind)


def test_T_rises_before_a_collision_the_greedy_agent_causes():
    r = _route("highway")
    w = World(r, config=WorldConfig(density_scale=0.0))
    lane_idx = r.legs[0].lane
    lon = w.road.network.get_lane(lane_idx).local_coordinates(w.ego.position)[0]
    parked = w.traffic.spawn_at(lane_idx, lon + 70.0, speed=0.0)
    parked.target_speed = 0.0
    ag = make_agent("greedy")
    ag.reset(r)
    Ts, crash = [], None
    while not w.done and w.frame < 300:
        o = observe(w)
        Ts.append(trigger.from_plan(o.plan, w.ego.speed).T)
        info = w.step(ag.act(o))
        if any(i.type == "collision_vehicle" for i in info.new_infractions):
            crash = w.frame
            break
    assert crash is not None, "greedy should hit the parked car"
    before = Ts[max(0, crash - 15) : crash]  # the last second
    assert max(before) > trigger.DEFAULT_THRESHOLD
    assert np.median(Ts[:10]) < trigger.DEFAULT_THRESHOLD


def test_T_rises_on_a_missed_turn():
    r = _route("intersection")
    w = World(r, config=WorldConfig(density_scale=0.0))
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
