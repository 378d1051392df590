"""Robot-gated intervention: the gate's requests, and supervisors that watch or attend only when
called (sim.hil.gate, sim.hil.supervisors)."""

from dataclasses import replace

import pytest

from sim.agents import make_agent
from sim.hil import trigger
from sim.hil.episode import EpisodeSession
from sim.hil.gate import RobotGate
from sim.hil.supervisors import ATTEND_S, PROFILES, SimulatedSupervisor, make_supervisor
from sim.world.control import Action
from sim.world.core import World, observe
from tests.sim.helpers import EMPTY, route_of
from tests.sim.test_trigger import _stopped_car_scene


def test_gate_thresholds_are_validated():
    with pytest.raises(ValueError, match="needs a P_to or an uncertainty"):
        RobotGate()
    for bad in (0.0, 1.0, -0.2, 1.5):
        with pytest.raises(ValueError, match="in \\(0, 1\\)"):
            RobotGate(p_to=bad)
    with pytest.raises(ValueError, match="> 0"):
        RobotGate(uncertainty=0.0)


def test_gate_requests_above_either_threshold():
    g = RobotGate(p_to=0.4, uncertainty=0.05)
    assert g.request(0.3, 0.01) is None
    assert g.request(0.41, 0.01) == "p_to"
    assert g.request(0.1, 0.06) == "uncertainty"
    assert g.request(0.5, 0.06) == "p_to"  # P_to first: the learned takeover signal
    assert g.request(None, None) is None  # no policy signal, no request
    assert RobotGate(p_to=0.4).request(0.1, 9.0) is None  # an unused threshold asks nothing
    assert RobotGate(uncertainty=0.05).request(0.99, None) is None  # no posterior


class _Scripted:
    """A learned policy whose P_to follows a script (and whose action is the base's own)."""

    def __init__(self, p_tos: list[float]) -> None:
        self.p_tos, self.i = p_tos, 0

    def reset(self) -> None:
        self.i = 0

    def act(self, observation):
        p = self.p_tos[min(self.i, len(self.p_tos) - 1)]
        self.i += 1
        return Action(0.0, 0.3, 0.0), p, 0.01


def test_the_session_records_requests_and_counts_them():
    # P_to over 0.5 on frames 3-5 and 10: two requests, four frames.
    script = [0.1] * 3 + [0.9] * 3 + [0.1] * 4 + [0.9] + [0.1] * 9
    s = EpisodeSession("tiny-00", "expert", policy=_Scripted(script), gate=RobotGate(p_to=0.5),
                       config=EMPTY, max_steps=20)  # fmt: skip
    recs = [r for r in iter(s.step, None)]
    assert [r.frame for r in recs if r.request == "p_to"] == [3, 4, 5, 10]
    assert all(r.request is None for r in recs if r.frame not in (3, 4, 5, 10))
    res = s.result()
    assert (res.requests, res.request_frames) == (2, 4)
    assert res.to_json()["requests"] == 2
    # Without a gate the same policy requests nothing.
    s2 = EpisodeSession("tiny-00", "expert", policy=_Scripted(script), config=EMPTY, max_steps=20)
    assert all(r.request is None for r in iter(s2.step, None)) and s2.result().requests == 0


def _greedy_with(w: World, sup, request_at=lambda frame: None, frames: int = 450):
    """Drive greedy under ``sup``; returns (first takeover frame, first T crossing, crashed)."""
    ag = make_agent("greedy")
    ag.reset(w.route)
    sup.reset(w.route)
    first_iv = first_T = None
    while not w.done and w.frame < frames:
        o = observe(w, privileged=True)
        tv = trigger.from_plan(o.plan, w.ego.speed)
        if first_T is None and sup.profile.threshold < tv.T:
            first_T = w.frame
        iv = sup.step(o, ag.act(replace(o, privileged=None)), tv, request_at(w.frame))
        if iv is not None and first_iv is None:
            first_iv = w.frame
        info = w.step(iv.action if iv is not None else ag.act(replace(o, privileged=None)))
        if any(i.type == "collision_vehicle" for i in info.new_infractions):
            return first_iv, first_T, True
    return first_iv, first_T, False


def test_a_supervisor_attending_to_requests_acts_only_once_called():
    # A stopped car on greedy's lane, and a supervisor whose T threshold is out of reach, so
    # only its own foresight or the robot can bring it in. Watching, it foresees the collision
    # and rescues greedy; attending to requests with none made, it never looks and greedy
    # crashes; called by the robot from the start, it looks all along and acts as the watcher.
    prof = replace(PROFILES["experienced"], threshold=9.0)
    watch = SimulatedSupervisor(prof)
    w = _stopped_car_scene(False)
    iv_w, first_T, crashed = _greedy_with(w, watch)
    assert not crashed and iv_w is not None and first_T is None
    assert watch.attended_frames == w.frame
    idle = SimulatedSupervisor(prof, attention="requests")
    iv_i, _, crashed_i = _greedy_with(_stopped_car_scene(False), idle)
    assert iv_i is None and crashed_i and idle.attended_frames == 0
    called = SimulatedSupervisor(prof, attention="requests")
    iv_c, _, crashed_c = _greedy_with(_stopped_car_scene(False), called, lambda f: "p_to")
    assert not crashed_c and iv_c == iv_w
    # Called only after the watcher would have acted, it acts later than the watcher.
    late = SimulatedSupervisor(prof, attention="requests")
    iv_l, _, _ = _greedy_with(_stopped_car_scene(False), late,
                              lambda f: "uncertainty" if f >= iv_w + 3 else None)  # fmt: skip
    assert iv_l is not None and iv_l >= iv_w + 3


def test_a_call_on_a_fine_scene_costs_attention_not_control():
    # The expert on an empty road: one robot request brings the supervisor to look for
    # ATTEND_S, and it never takes over.
    r = route_of("highway")
    s = EpisodeSession(r, "expert", supervisor=make_supervisor("experienced", attention="requests"),
                       policy=_Scripted([0.1] * 20 + [0.9] + [0.1] * 24), gate=RobotGate(p_to=0.5),
                       config=EMPTY, max_steps=90)  # fmt: skip
    recs = list(iter(s.step, None))
    res = s.result()
    assert all(rec.intervention == "none" for rec in recs)
    assert res.requests == 1
    # It looked from the request (frame 20) for ATTEND_S (30 frames at 15 Hz), inclusive.
    assert res.attended_frames == int(ATTEND_S * 15) + 1
    watch = EpisodeSession(r, "expert", supervisor=make_supervisor("experienced"), config=EMPTY,
                           max_steps=90)  # fmt: skip
    list(iter(watch.step, None))
    assert watch.result().attended_frames == 90


def test_a_spent_budget_still_counts_the_frames_it_watched():
    s = EpisodeSession(route_of("highway"), "weak", supervisor=make_supervisor("experienced", 0),
                       config=EMPTY, max_steps=30)  # fmt: skip
    recs = list(iter(s.step, None))
    assert all(r.intervention == "none" for r in recs) and s.result().attended_frames == 30


def test_attention_is_validated():
    with pytest.raises(ValueError, match="attention"):
        make_supervisor("experienced", attention="nap")
