"""The paired promotion rule (workflow.validation.promotion_decision) on both sides of it."""

import pytest

from workflow.validation import promotion_decision

R = [f"s4/r{i}" for i in range(16)]


def _val(ds: list[float], is_: list[float] | None = None) -> dict:
    is_ = is_ or [1.0] * len(ds)
    return {"ds": sum(ds) / len(ds), "is": sum(is_) / len(is_), "routes": dict(zip(R, ds, strict=True)),
            "routes_is": dict(zip(R, is_, strict=True))}  # fmt: skip


OPT = [50.0 + 3 * (i % 5) for i in range(16)]


def test_a_consistent_gain_is_promoted_with_its_standard_error():
    cand = [x + 4.0 + (i % 3) for i, x in enumerate(OPT)]  # +4..+6 on every route
    d = promotion_decision(_val(cand), _val(OPT))
    assert d["promoted"] and d["routes"] == 16
    assert d["delta_ds"] == pytest.approx(4.9375, abs=1e-3) and 0.1 < d["se"] < 0.3


def test_a_gain_from_one_lucky_route_is_not():
    cand = list(OPT)
    cand[0] += 40.0  # mean +2.5, but SE 2.5: within noise
    d = promotion_decision(_val(cand), _val(OPT))
    assert d["delta_ds"] == pytest.approx(2.5) and d["se"] == pytest.approx(2.5)
    assert not d["promoted"] and "<=" in d["why"]


def test_a_gain_bought_with_infractions_is_not():
    cand = [x + 5.0 for x in OPT]
    d = promotion_decision(_val(cand, [0.97] * 16), _val(OPT))
    assert d["delta_is"] == pytest.approx(-0.03) and not d["promoted"]
    assert promotion_decision(_val(cand, [0.995] * 16), _val(OPT))["promoted"]


def test_a_tie_and_disjoint_routes_are_not():
    assert not promotion_decision(_val(OPT), _val(OPT))["promoted"]
    other = {"ds": 90.0, "is": 1.0, "routes": {"x": 90.0}}
    d = promotion_decision(other, _val(OPT))
    assert not d["promoted"] and d["routes"] == 0
