"""Agents, supervisors and the episode runner."""

import dataclasses

import pytest

from sim.agents import make_agent, registered_agents
from sim.control import Action
from sim.episode import FrameRecord, blend, drive, run_episode, run_route
from sim.supervisors import make_supervisor


def test_registry_and_errors():
    assert {"random", "greedy", "weak", "medium", "strong", "expert"} <= set(registered_agents())
    with pytest.raises(KeyError, match="known agents"):
        make_agent("nobody")
    with pytest.raises(KeyError, match="known"):
        make_agent  # noqa: B018
        make_supervisor("tired")
    with pytest.raises(ValueError):
        make_supervisor("experienced", budget=-1)


@pytest.mark.parametrize("name", ["random", "greedy", "weak", "medium", "strong"])
def test_base_agents_are_not_privileged_and_deterministic(name):
    seen = []

    def check(rec: FrameRecord) -> None:
        assert rec.observation.privileged is None
        seen.append(rec.a_exec)

    a = run_route("tiny-02", name, seed=4, on_frame=check, max_steps=120)
    first = list(seen)
    seen.clear()
    b = run_route("tiny-02", name, seed=4, on_frame=check, max_steps=120)
    assert first == seen and a.ds == b.ds


def test_records_are_frozen_and_complete():
    gen = run_episode("tiny-01", "weak", supervisor=make_supervisor("experienced"))
    recs = []
    res = drive(gen, recs.append)
    assert len(recs) == res.steps
    r = recs[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.frame = 3  # type: ignore[misc]
    for rec in recs:
        assert rec.intervention in ("none", "prompt", "manual")
        if rec.intervention == "none":
            assert rec.a_human is None and rec.a_exec == rec.a_base
        else:
            assert rec.a_exec == rec.a_human
        assert (
            pytest.approx(rec.trigger.obstacle + rec.trigger.path + rec.trigger.state)
            == rec.trigger.T
        )
        assert rec.p_to is None and rec.uncertainty is None
    assert recs[-1].done


def test_blend_is_eq4():
    a = blend(Action(1.0, 1.0, 0.0), Action(-1.0, 0.0, 1.0), 0.25)
    assert a.steer == pytest.approx(0.25 * 1 + 0.75 * -1)
    assert a.throttle == pytest.approx(0.25) and a.brake == pytest.approx(0.75)


def _interventions(rid, agent, sup):
    frames = []
    res = run_route(rid, agent, supervisor=sup, on_frame=lambda r: frames.append(r))
    return res, frames


@pytest.mark.parametrize("rid", ["tiny-02", "short-07"])
def test_experienced_supervisor_rescues_the_weak_agent(rid):
    alone = run_route(rid, "weak")
    sup, frames = _interventions(rid, "weak", make_supervisor("experienced"))
    assert alone.ds < 100.0, "choose a route the weak agent fails"
    assert sup.ds > alone.ds
    assert sup.interventions >= 1
    kinds = {f.intervention for f in frames}
    assert kinds & {"manual", "prompt"}


def test_reaction_time_and_release():
    res, frames = _interventions("tiny-02", "weak", make_supervisor("inexperienced"))
    iv = [f for f in frames if f.intervention != "none"]
    assert iv, "expected an intervention"
    # It hands control back: not every frame after the first intervention is intervened.
    after = frames[frames.index(iv[0]) :]
    assert any(f.intervention == "none" for f in after) or res.completed


def test_budget_caps_intervention_frames():
    none = run_route("short-07", "weak", supervisor=make_supervisor("experienced", budget=0))
    assert none.intervention_frames == []
    capped = run_route("short-07", "weak", supervisor=make_supervisor("experienced", budget=20))
    assert 0 < len(capped.intervention_frames) <= 20
