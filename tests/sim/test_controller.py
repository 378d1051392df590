"""The command-following controller executes high-level commands from the map alone."""

import numpy as np
import pytest

from sim.agents.controller import CommandController
from sim.world.control import Action
from sim.world.core import World, observe
from tests.sim.helpers import EMPTY, place_ego, route_of


def _route(kind, **want):
    return route_of(kind, ("tiny", "short", "long"), **want)


def _drive(w, ctrl, steps, until=None):
    for _ in range(steps):
        o = observe(w)
        m = o.motion
        w.step(ctrl.drive(m.x, m.y, m.heading, m.speed, o.perception))
        if until is not None and until(w):
            break


def _cmd(w, ctrl, cmd):
    m = w.motion
    return ctrl.command(cmd, ctrl.lane_of(m.x, m.y, m.heading), (m.x, m.y))


@pytest.mark.parametrize(("cmd", "to"), [("change_lane_left", 0), ("change_lane_right", 2)])
def test_lane_changes_from_the_middle_lane_are_done(cmd, to):
    r = _route("highway")
    w = World(r, config=EMPTY)
    road = w.ego.lane_index[:2]
    assert len(w.road.network.graph[road[0]][road[1]]) == 3, "a 3-lane highway"
    place_ego(w, (*road, 1), 5.0, speed=10.0)
    w.step(Action(0.0, 0.3, 0.0))  # refresh the motion state at the new place
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, cmd)
    assert st.status == "active", st.message
    _drive(w, ctrl, 200, until=lambda w: st.status == "done")
    assert st.status == "done"
    assert w.ego.lane_index[2] == to
    lane = w.road.network.get_lane(w.ego.lane_index)
    assert abs(lane.local_coordinates(w.ego.position)[1]) < 0.5  # centred in the new lane


@pytest.mark.parametrize(
    ("cmd", "lane", "side"), [("change_lane_left", 0, "left"), ("change_lane_right", 2, "right")]
)
def test_lane_change_at_the_edge_is_impossible(cmd, lane, side):
    r = _route("highway")
    w = World(r, config=EMPTY)
    place_ego(w, (*w.ego.lane_index[:2], lane), 5.0, speed=10.0)
    w.step(Action(0.0, 0.3, 0.0))
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, cmd)
    assert st.status == "impossible" and f"no lane to the {side}" in st.message


@pytest.mark.parametrize(
    ("cmd", "arm"), [("turn_right", "S"), ("turn_left", "N"), ("turn_straight", "E")]
)
def test_turns_at_the_next_intersection(cmd, arm):
    r = _route("intersection")
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)
    ctrl.obey_lights = False
    st = _cmd(w, ctrl, cmd)
    assert st.status == "active"
    _drive(w, ctrl, 300, until=lambda w: st.status == "done")
    assert st.status == "done"
    _drive(w, ctrl, 30)
    assert w.ego.lane_index[0].endswith(f"{arm}o") or w.ego.lane_index[1].endswith(f"{arm}o")


@pytest.mark.parametrize("n", [1, 2, 3])
def test_roundabout_exit_n(n):
    r = _route("roundabout")
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, f"roundabout_exit_{n}")
    _drive(w, ctrl, 500, until=lambda w: st.status == "done")
    assert st.status == "done"
    arm = "WSEN"[n]
    _drive(w, ctrl, 20)
    assert arm in w.ego.lane_index[0][-2:] + w.ego.lane_index[1][-2:]


def test_take_exit_moves_right_and_takes_the_ramp():
    r = _route("exit", take=True)
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, "take_exit")
    assert st.status == "active"
    _drive(w, ctrl, 900, until=lambda w: st.status == "done")
    assert st.status == "done"
    assert r.builder.road_kind[w.ego.lane_index[:2]] == "exit_ramp"


def test_stop_then_go():
    r = _route("highway")
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, "stop")
    _drive(w, ctrl, 150, until=lambda w: w.ego.speed < 0.05)
    assert w.ego.speed < 0.05 and st.status in ("active", "done")
    _cmd(w, ctrl, "go")
    _drive(w, ctrl, 60)
    assert w.ego.speed > 3.0


def test_slow_down_reduces_cruise_speed():
    r = _route("highway")
    a, b = World(r, config=EMPTY), World(r, config=EMPTY)
    ca, cb = CommandController(r), CommandController(r)
    _cmd(b, cb, "slow_down")
    _drive(a, ca, 120)
    _drive(b, cb, 120)
    assert b.ego.speed < 0.85 * a.ego.speed


def test_turn_with_no_junction_ahead_is_impossible():
    r = _route("highway")
    w = World(r, config=EMPTY)
    ctrl = CommandController(r)
    st = _cmd(w, ctrl, "turn_left")
    assert st.status == "impossible" and "no junction" in st.message


def test_unknown_command_raises():
    r = _route("highway")
    with pytest.raises(ValueError, match="known"):
        CommandController(r).command("fly")


def test_controller_is_deterministic():
    r = _route("roundabout")
    xs = []
    for _ in range(2):
        w = World(r, seed=1)
        ctrl = CommandController(r)
        _cmd(w, ctrl, "roundabout_exit_2")
        _drive(w, ctrl, 120)
        xs.append(np.array(w.ego.position))
    assert np.array_equal(xs[0], xs[1])
