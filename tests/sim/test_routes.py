"""The route suite: shape rules, determinism, seeds, instructions, conditions."""

import pytest

from sim.road.routes import GROUPS, get_route, get_spec, parse_route_id, suite_ids
from sim.world.conditions import CONDITIONS


@pytest.fixture(scope="module")
def suite():
    return [get_route(rid) for rid in suite_ids(0)]


def test_suite_has_32_16_16(suite):
    counts = {}
    for r in suite:
        counts[r.spec.group] = counts.get(r.spec.group, 0) + 1
    assert counts == {"long": 32, "short": 16, "tiny": 16}
    assert len({r.id for r in suite}) == 64


def test_shape_rules(suite):
    for r in suite:
        g = r.spec.group
        if g == "long":
            assert r.length >= 800, r.id
            assert r.n_manoeuvres >= 3, r.id
            assert len(set(r.scenarios)) >= 2, r.id
        elif g == "short":
            assert 250 <= r.length <= 600, r.id
        else:
            assert r.length <= 200, r.id
            assert r.n_manoeuvres == 1, r.id


def test_all_five_scenarios_and_16_conditions_are_used(suite):
    scen = set().union(*(set(r.scenarios) for r in suite))
    assert scen == {"highway", "exit", "merge", "roundabout", "intersection"}
    assert {r.spec.condition for r in suite} == set(CONDITIONS)
    assert len(CONDITIONS) == 16


def test_time_limit_formula(suite):
    for r in suite[:5]:
        assert r.time_limit == pytest.approx(0.8 * r.length + 5.0)


def test_instructions_announce_manoeuvres_ahead(suite):
    for r in suite:
        ss = [i.s for i in r.instructions]
        assert ss == sorted(ss), r.id
        assert r.instructions[0].s == 0.0
        for ins in r.instructions:
            assert ins.s <= ins.manoeuvre_s + 1e-6
        texts = " ".join(i.text for i in r.instructions)
        for m in r.manoeuvres:
            assert m.text in texts


def test_routes_are_deterministic():
    a, b = get_route("long-05"), get_route("long-05")
    assert a.spec == b.spec
    assert a.length == pytest.approx(b.length)
    assert (a.plan.points == b.plan.points).all()


def test_other_seeds_draw_fresh_suites_of_the_same_shape():
    ids = suite_ids(777)
    assert len(ids) == 64 and ids[0] == "s777/long-00"
    r = get_route("s777/long-03")
    assert r.spec.seed == 777 and r.length >= 800
    assert get_spec("s777/long-03").modules != get_spec("long-03").modules or (
        get_spec("s777/long-03").density != get_spec("long-03").density
    )


@pytest.mark.parametrize("bad", ["long-32", "tiny-16", "foo", "s/long-01", "long-1", ""])
def test_unknown_route_ids_raise_keyerror_with_help(bad):
    with pytest.raises(KeyError) as e:
        parse_route_id(bad)
    assert "route" in str(e.value)


def test_group_sizes_constant():
    assert GROUPS == {"long": 32, "short": 16, "tiny": 16}
