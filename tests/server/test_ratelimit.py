"""The WebSockets' per-connection message budget (issue "guard" 4), on a fake clock."""

import pytest

from server.ratelimit import RateLimit


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def send(limit: RateLimit, clock: Clock, hz: float, seconds: float) -> int:
    """Send at ``hz`` for ``seconds``; return how many were let through (stops once closed)."""
    passed = 0
    for _ in range(int(hz * seconds)):
        clock.t += 1.0 / hz
        passed += limit.take()
        if limit.abusive:
            break
    return passed


def test_a_burst_passes_then_the_rate_holds():
    clock = Clock()
    limit = RateLimit(100.0, 50.0, clock=clock)
    assert sum(limit.take() for _ in range(50)) == 50  # the burst, at one instant
    assert not limit.take() and limit.dropped == 1
    clock.t += 0.25
    assert sum(limit.take() for _ in range(40)) == 25  # 0.25 s refills 25
    assert not limit.abusive


def test_a_client_within_its_rate_is_never_throttled():
    clock = Clock()
    limit = RateLimit(100.0, 50.0, clock=clock)
    assert send(limit, clock, 90.0, 60.0) == 90 * 60
    assert limit.dropped == 0 and not limit.abusive


def test_a_little_over_the_rate_is_throttled_not_closed():
    clock = Clock()
    limit = RateLimit(100.0, 50.0, clock=clock)
    passed = send(limit, clock, 150.0, 60.0)
    assert not limit.abusive
    assert passed == pytest.approx(100 * 60 + 50, abs=2)  # the rate (and the first burst)


@pytest.mark.parametrize("times", [2.5, 5.0, 100.0])
def test_a_flood_is_closed_within_a_second(times):
    """A flood at k x the rate: drops pile up at (k - 2) x rate beyond the leak (the refill
    tokens let one in k through). Counting drops in a row would never close it."""
    clock = Clock()
    limit = RateLimit(100.0, 50.0, clock=clock)
    t0 = clock.t
    send(limit, clock, 100.0 * times, 10.0)
    assert limit.abusive
    assert clock.t - t0 < 1.5
    assert "100/s" in limit.reason()


def test_bad_limits_are_refused():
    for rate, burst in ((0.0, 10.0), (10.0, 0.5), (-1.0, 5.0)):
        with pytest.raises(ValueError):
            RateLimit(rate, burst)
