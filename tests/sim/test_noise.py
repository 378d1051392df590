"""Steering-noise injection (sim/hil/noise.py): only steer moves, bounded, seeded, and episodes
keep the agent's own action as a_base."""

import numpy as np
import pytest

from sim.hil.episode import run_episode
from sim.hil.noise import SteerNoise
from sim.hil.supervisors import make_supervisor
from sim.world.control import Action

DT = 1 / 15


def _offsets(noise: SteerNoise, seconds: float) -> np.ndarray:
    return np.array([noise.offset(k * DT, DT) for k in range(int(seconds / DT))])


def test_perturbations_are_bounded_triangles_at_the_configured_rate():
    n = SteerNoise(amplitude=0.2, rate=0.2, seed=3)
    off = _offsets(n, 600.0)
    assert np.abs(off).max() <= 0.2 + 1e-9
    # Fraction of time perturbed ~ rate * mean duration / (1 + rate * mean duration) = 1/6.
    frac = float((off != 0).mean())
    assert 0.10 < frac < 0.24
    # Each event rises and falls once with one sign (a triangle), peaking >= half the amplitude.
    events, cur = [], []
    for v in off:
        if v != 0:
            cur.append(v)
        elif cur:
            events.append(np.array(cur))
            cur = []
    assert len(events) > 50
    for ev in events:
        assert (np.sign(ev) == np.sign(ev[0])).all()
        k = int(np.argmax(np.abs(ev)))
        assert (np.diff(np.abs(ev[: k + 1])) >= -1e-9).all()
        assert (np.diff(np.abs(ev[k:])) <= 1e-9).all()
        assert np.abs(ev).max() >= 0.2 * 0.5 * 0.7  # sampled near the peak


def test_noise_is_seeded_and_leaves_throttle_and_brake():
    a, b = _offsets(SteerNoise(seed=1), 120), _offsets(SteerNoise(seed=1), 120)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, _offsets(SteerNoise(seed=2), 120))
    n = SteerNoise(amplitude=0.5, rate=100.0, seed=0)
    n.offset(0.0, DT)
    out = n(Action(0.9, 0.3, 0.0), 0.3, DT)
    assert out.throttle == 0.3 and out.brake == 0.0 and -1.0 <= out.steer <= 1.0


@pytest.mark.parametrize(
    "kw", [dict(amplitude=0.0), dict(amplitude=1.5), dict(rate=-1.0), dict(duration_s=(1.0, 0.5))]
)
def test_bad_noise_configs_are_refused(kw):
    with pytest.raises(ValueError):
        SteerNoise(**kw)


def test_episode_executes_the_noise_but_records_the_agents_action():
    gen = run_episode("tiny-01", "expert", seed=4, noise=SteerNoise(amplitude=0.2, rate=0.5))
    frames = list(_drain(gen))
    diff = [f for f in frames if f.a_exec.steer != f.a_base.steer]
    assert len(diff) > 10
    for f in diff:
        assert abs(f.a_exec.steer - f.a_base.steer) <= 0.2 + 1e-9
        assert (f.a_exec.throttle, f.a_exec.brake) == (f.a_base.throttle, f.a_base.brake)
    # The perturbation really moves the car off the path more than the clean drive does.
    clean = list(_drain(run_episode("tiny-01", "expert", seed=4)))
    lat = max(abs(f.observation.motion.lateral) for f in frames)
    assert lat > 2 * max(abs(f.observation.motion.lateral) for f in clean)


def test_a_human_intervention_is_never_perturbed():
    sup = make_supervisor("experienced", None, 0)
    gen = run_episode("tiny-02", "weak", supervisor=sup, seed=0, noise=SteerNoise(rate=2.0))
    frames = list(_drain(gen))
    iv = [f for f in frames if f.a_human is not None]
    assert iv, "the supervisor should intervene on the weak agent"
    assert all(f.a_exec == f.a_human for f in iv)


def _drain(gen):
    while True:
        try:
            yield next(gen)
        except StopIteration:
            return
