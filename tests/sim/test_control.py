"""The action mapping: ranges, inversion, and highway-env's normalised form."""

import numpy as np
import pytest

from sim.world.control import (
    BRAKE_DECEL,
    STEER_MAX_RAD,
    THROTTLE_ACCEL,
    Action,
    from_dynamics,
    to_dynamics,
    to_highway_env,
)


def test_mapping_constants():
    assert to_dynamics(Action(1.0, 1.0, 0.0)) == (THROTTLE_ACCEL, STEER_MAX_RAD)
    assert to_dynamics(Action(-0.5, 0.0, 1.0)) == (-BRAKE_DECEL, -0.5 * STEER_MAX_RAD)


@pytest.mark.parametrize("seed", range(5))
def test_round_trip_is_exact_for_canonical_actions(seed):
    rng = np.random.default_rng(seed)
    for _ in range(200):
        steer = float(rng.uniform(-1, 1))
        if rng.random() < 0.5:
            a = Action(steer, float(rng.uniform(0, 1)), 0.0)
        else:
            a = Action(steer, 0.0, float(rng.uniform(0, 1)))
        b = from_dynamics(*to_dynamics(a))
        assert np.allclose(a.as_array(), b.as_array(), atol=1e-12)


def test_both_pedals_map_to_equivalent_canonical_action():
    a = Action(0.1, 0.5, 0.25)  # net 4*0.5 - 8*0.25 = 0
    b = from_dynamics(*to_dynamics(a))
    assert to_dynamics(a) == pytest.approx(to_dynamics(b))
    assert b.throttle == 0.0 or b.brake == 0.0


def test_highway_env_normalisation_matches_ranges():
    n = to_highway_env(Action(1.0, 1.0, 0.0))
    assert n[0] == pytest.approx(1.0) and n[1] == pytest.approx(1.0)
    n = to_highway_env(Action(-1.0, 0.0, 1.0))
    assert n[0] == pytest.approx(-1.0) and n[1] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    "kwargs", [{"steer": 1.5}, {"throttle": -0.1}, {"brake": 2.0}, {"steer": float("nan")}]
)
def test_invalid_actions_are_rejected(kwargs):
    with pytest.raises(ValueError):
        Action(**kwargs)


def test_mirror_negates_steer_only():
    assert Action(0.3, 0.2, 0.0).mirrored() == Action(-0.3, 0.2, 0.0)
