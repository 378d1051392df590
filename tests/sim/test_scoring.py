"""LB-1.0 scoring: RC, IS, DS and the terminal tests."""

import pytest

from sim.world.scoring import BLOCKED_TIME, PENALTY, RouteScore, Scorer


def _update(sc, t, progress, speed=5.0, lateral=0.0, goal=100.0, moved=0.5, outside=False, frame=0):
    sc.update(frame, t, 0.0, 0.0, speed, progress, lateral, goal, moved, outside)


def test_penalties_are_the_leaderboard_table():
    assert PENALTY == {
        "collision_pedestrian": 0.50,
        "collision_vehicle": 0.60,
        "collision_layout": 0.65,
        "red_light": 0.70,
        "stop_sign": 0.80,
    }


def test_is_is_multiplicative_and_ds_is_rc_times_is():
    sc = Scorer(200.0, 1000.0)
    _update(sc, 1.0, 100.0)
    sc.add(1, 1.0, "collision_vehicle", 0, 0)
    sc.add(2, 2.0, "red_light", 0, 0)
    sc.add(3, 3.0, "collision_layout", 0, 0)
    s = sc.score
    assert s.rc == pytest.approx(50.0)
    assert s.infraction_score == pytest.approx(0.6 * 0.7 * 0.65)
    assert s.ds == pytest.approx(50.0 * 0.6 * 0.7 * 0.65)


def test_outside_lanes_factor():
    sc = Scorer(100.0, 1000.0)
    _update(sc, 0.1, 10.0, moved=10.0, outside=True)
    assert sc.score.outside_percentage == pytest.approx(10.0)
    assert sc.score.infraction_score == pytest.approx(0.9)


def test_completion_needs_99_percent_and_10_m():
    sc = Scorer(100.0, 1000.0)
    _update(sc, 1.0, 99.5, goal=12.0)
    assert not sc.score.completed and sc.score.rc == pytest.approx(99.5)
    _update(sc, 2.0, 99.5, goal=9.0)
    assert sc.score.completed and sc.score.rc == 100.0 and sc.done
    sc2 = Scorer(100.0, 1000.0)
    _update(sc2, 1.0, 98.0, goal=2.0)
    assert not sc2.score.completed


def test_rc_is_frozen_after_an_early_end_and_progress_never_decreases():
    sc = Scorer(100.0, 10.0)
    _update(sc, 1.0, 40.0)
    _update(sc, 2.0, 30.0)  # went backwards: RC keeps its maximum
    assert sc.score.rc == pytest.approx(40.0)
    _update(sc, 10.0, 41.0)  # timeout at the limit
    assert sc.score.failure == "route_timeout"
    _update(sc, 11.0, 90.0)
    assert sc.score.rc == pytest.approx(41.0)
    assert sc.score.infraction_score == 1.0  # no multiplier for the terminal events


def test_route_deviation_ends_route():
    sc = Scorer(100.0, 1000.0)
    _update(sc, 1.0, 20.0, lateral=31.0)
    assert sc.score.failure == "route_deviation"


def test_blocked_after_60_s_below_0_1_m_s():
    sc = Scorer(1000.0, 10_000.0)
    t = 0.0
    while t < BLOCKED_TIME - 0.5:
        _update(sc, t, 10.0, speed=0.05)
        t += 0.5
    assert not sc.done
    _update(sc, BLOCKED_TIME + 0.01, 10.0, speed=0.0)
    assert sc.score.failure == "agent_blocked"


def test_moving_resets_blocked_timer():
    sc = Scorer(1000.0, 10_000.0)
    _update(sc, 0.0, 10.0, speed=0.0)
    _update(sc, 50.0, 10.0, speed=1.0)
    _update(sc, 100.0, 10.0, speed=0.0)
    assert not sc.done


def test_route_score_dict_has_fields():
    d = RouteScore(100.0).to_dict()
    assert {"ds", "rc", "is", "infractions"} <= set(d)
