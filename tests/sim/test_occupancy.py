"""The neighbour search's lane index (``sim.world.occupancy``) and the collision pass's
prefilter give highway-env's own answers, only faster."""

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane

from sim.hil.episode import EpisodeSession
from sim.road.routes import get_route
from sim.world.occupancy import ON_LANE_MARGIN, lane_box


def _lanes(route_id: str):
    net = get_route(route_id).builder.net
    return [lane for tos in net.graph.values() for lanes in tos.values() for lane in lanes]


def test_every_position_on_a_lane_is_inside_its_box():
    rng = np.random.default_rng(0)
    kinds = set()
    for lane in {
        id(la): la for r in ("long-00", "long-03", "short-02") for la in _lanes(r)
    }.values():
        box = lane_box(lane)
        assert box is not None
        kinds.add(type(lane))
        half = lane.width_at(0.0) / 2 + ON_LANE_MARGIN
        s = rng.uniform(-lane.VEHICLE_LENGTH - 1, lane.length + lane.VEHICLE_LENGTH + 1, 400)
        lat = rng.uniform(-half - 1, half + 1, 400)
        hits = 0
        for si, li in zip(s, lat, strict=True):
            p = lane.position(float(si), float(li))
            if lane.on_lane(p, margin=ON_LANE_MARGIN):
                hits += 1
                assert box[0] <= p[0] <= box[2] and box[1] <= p[1] <= box[3], (lane, si, li)
        assert hits > 100
        # ... and the box is a prefilter: not much bigger than the lane.
        area = (box[2] - box[0]) * (box[3] - box[1])
        span = lane.length + 2 * lane.VEHICLE_LENGTH + 12
        assert area <= span * span, (type(lane).__name__, area, span)
    assert kinds & {StraightLane}
    assert kinds & {CircularLane, SineLane}


def test_the_indexed_neighbour_search_answers_as_the_scan_does():
    s = EpisodeSession("long-02", "medium", max_steps=300)
    compared = found = on_two = 0
    while (rec := s.step()) is not None:
        if rec.frame % 10:
            continue
        road = s.world.road
        net = road.network
        queries = []
        for v in road.vehicles:
            if v.lane_index:
                lanes = [v.lane_index, *net.side_lanes(v.lane_index)]
                queries += [(v, road._search_lanes(li), li) for li in lanes]
        scanned = [road._candidates(v, offs) for v, offs, _ in queries]
        answers = [road.neighbour_vehicles(v, li) for v, _, li in queries]
        road._occupancy.freeze(road.vehicles)
        try:
            indexed = [road._candidates(v, offs) for v, offs, _ in queries]
            assert [road.neighbour_vehicles(v, li) for v, _, li in queries] == answers
        finally:
            road._occupancy.thaw()
        assert indexed == scanned  # the same vehicles, in order, at the same coordinates
        compared += len(queries)
        found += sum(f is not None for f, _ in answers) + sum(r is not None for _, r in answers)
        # vehicles on two searched lanes at once (where lanes meet) count on the first
        for v, offs, _ in queries:
            for o in road.vehicles:
                on = [la.on_lane(o.position, margin=1) for la, _ in offs]
                on_two += o is not v and sum(on) > 1
    assert compared > 200 and found > 50 and on_two > 0, (compared, found, on_two)
