"""Agents, supervisors and the episode runner."""

import dataclasses

import numpy as np
import pytest

from sim.agents import make_agent, registered_agents
from sim.hil.episode import FrameRecord, blend, drive, run_episode, run_route
from sim.hil.supervisors import make_supervisor
from sim.world.control import Action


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


def _red_light_frames(profile: str):
    frames: list = []
    run_route("s5/long-02", "weak", supervisor=make_supervisor(profile), on_frame=frames.append,
              max_steps=450)  # fmt: skip
    red = [f for f in frames if f.observation.plan.light_ahead == "red"
           and 0 < f.observation.plan.light_distance < 12.0]  # fmt: skip
    assert red, "the route's first light must be red on approach"
    assert any(f.a_base.throttle > 0.5 for f in red), "weak must want to run it"
    return frames, red


def test_a_red_hold_supervisor_keeps_a_base_that_would_run_the_light_until_green():
    # s5/long-02 (a dev route): weak has chosen to run the first light.
    frames, red = _red_light_frames("experienced-red-hold")
    assert all(f.intervention != "none" for f in red if f.a_base.throttle > 0.05)
    assert frames[-1].infractions == 0  # nothing in 30 s: no red light
    assert frames[-1].observation.plan.s > 40.0  # it drove on after green


def test_the_experienced_supervisor_hands_back_standing_and_weak_creeps_over_the_line():
    # The default profile, as session 30 measured it (docs/measured.md): its red-light concern
    # needs 2 m/s, so it hands the stopped car back, weak creeps, and runs the light at 14.2 s.
    frames, red = _red_light_frames("experienced")
    handed = [f for f in red if f.intervention == "none" and f.a_base.throttle > 0.05
              and f.observation.motion.speed < 2.0]  # fmt: skip
    assert handed
    assert frames[-1].infractions >= 1


@pytest.mark.parametrize(("profile", "frames"), [("experienced", 5), ("inexperienced", 12)])
def test_reaction_time_and_release(profile, frames):
    """Each takeover lands ``reaction_s`` (0.3 / 0.8 s = 5 / 12 frames at 15 Hz) after the
    concern that caused it; control returns once the situation stays resolved for
    ``release_s``, and the agent then drives again."""
    sup = make_supervisor(profile)
    res, recs = _interventions("short-07", "weak", sup)
    ev = sup.events
    takeovers = [i for i, e in enumerate(ev) if e.kind == "takeover"]
    releases = [e for e in ev if e.kind == "release"]
    assert takeovers and releases, ev
    for i in takeovers:
        concern = next(e for e in reversed(ev[:i]) if e.kind == "concern")
        assert round((ev[i].time - concern.time) * 15) == frames, (concern, ev[i])
    # The first intervened frame is the one the first takeover names.
    first_iv = next(r for r in recs if r.intervention != "none")
    assert first_iv.time == pytest.approx(ev[takeovers[0]].time)
    by_time = {round(r.time, 4): k for k, r in enumerate(recs)}
    hold = round(sup.profile.release_s * 15)
    for rel in releases:
        k = by_time[round(rel.time, 4)]
        assert recs[k].intervention == "none"  # the agent drives the release frame
        # The last release_s before it were intervened and resolved (T under half the threshold).
        before = recs[k - hold : k]
        assert all(r.intervention != "none" for r in before)
        assert all(0.5 * sup.profile.threshold > r.trigger.T for r in before)
    assert sum(r.intervention == "none" for r in recs[by_time[round(releases[0].time, 4)] :]) > 15


def test_budget_caps_intervention_frames():
    none = run_route("short-07", "weak", supervisor=make_supervisor("experienced", budget=0))
    assert none.intervention_frames == []
    capped = run_route("short-07", "weak", supervisor=make_supervisor("experienced", budget=20))
    assert 0 < len(capped.intervention_frames) <= 20


class _ConstPolicy:
    """A learned policy that always proposes ``action`` with takeover probability ``p_to``."""

    def __init__(self, action: Action, p_to: float) -> None:
        self.action, self.p_to, self.resets, self.calls = action, p_to, 0, 0

    def reset(self) -> None:
        self.resets += 1

    def act(self, observation):
        assert observation.cameras is not None and observation.privileged is None
        self.calls += 1
        return self.action, self.p_to, 0.25


@pytest.mark.parametrize("p_to", [0.0, 0.3, 1.0])
def test_run_episode_arbitrates_base_and_policy_by_eq4(p_to):
    pol = _ConstPolicy(Action(-0.4, 0.0, 0.8), p_to)
    recs = []
    gen = run_episode("tiny-03", "greedy", policy=pol, max_steps=40)
    res = drive_all(gen, recs)
    assert pol.resets == 1 and pol.calls == len(recs) == res.steps == 40
    for r in recs:
        assert r.p_to == p_to and r.uncertainty == 0.25
        want = blend(pol.action, r.a_base, p_to)
        assert np.allclose(r.a_exec.as_array(), want.as_array(), atol=1e-6)
    if p_to == 1.0:  # MOBC alone: it brakes hard, so the car slows whatever greedy wants
        assert recs[-1].observation.motion.speed < recs[0].observation.motion.speed


def test_a_supervisor_overrides_both_base_and_policy():
    pol = _ConstPolicy(Action(0.0, 1.0, 0.0), 1.0)
    recs = []
    drive_all(
        run_episode("tiny-02", "weak", supervisor=make_supervisor("experienced"), policy=pol), recs
    )
    iv = [r for r in recs if r.intervention != "none"]
    assert iv and all(r.a_exec == r.a_human for r in iv)


def drive_all(gen, recs):
    return drive(gen, recs.append)


def test_a_session_stopped_at_any_frame_still_has_its_score():
    from sim.hil.episode import EpisodeSession

    full = run_route("tiny-03", "expert")
    s = EpisodeSession("tiny-03", "expert")
    recs = [s.step() for _ in range(40)]
    part = s.result()
    assert part.steps == 40 and recs[-1].frame == 39 and not s.done
    assert 0.0 < part.rc < 100.0 and part.ds == pytest.approx(part.rc * part.is_, abs=0.1)
    while s.step() is not None:
        pass
    assert s.done and s.step() is None
    end = s.result()
    assert (end.ds, end.rc, end.steps) == (full.ds, full.rc, full.steps)
