"""The supervision phase table, the request/consume controls and the live supervisor."""

import threading

import pytest

from sim.hil.trigger import TriggerValue
from sim.road.routes import get_route
from sim.world.core import World, observe
from workflow.control import (
    BRAKE,
    EVENTS,
    HUMAN_PHASES,
    TRANSITIONS,
    ControlEvents,
    HumanInput,
    IllegalTransition,
    LiveSupervisor,
    Phase,
    allowed,
    transition,
)


def test_table_uses_known_events_and_every_phase_can_reset():
    assert {e for (_, e) in TRANSITIONS} <= set(EVENTS)
    for p in Phase:
        assert transition(p, "reset") == Phase.AUTONOMOUS
    # Every phase is reachable from AUTONOMOUS.
    seen, todo = {Phase.AUTONOMOUS}, [Phase.AUTONOMOUS]
    while todo:
        p = todo.pop()
        for (src, _), dst in TRANSITIONS.items():
            if src == p and dst not in seen:
                seen.add(dst)
                todo.append(dst)
    assert seen == set(Phase)


def test_deadman_holds_until_rearm():
    p = transition(Phase.AUTONOMOUS, "takeover")
    assert p == Phase.MANUAL
    p = transition(p, "deadman")
    assert p == Phase.DEADMAN
    for ev in ("release", "takeover", "prompt", "alert"):
        assert not allowed(p, ev)
        with pytest.raises(IllegalTransition, match="rearm"):
            transition(p, ev)
    assert transition(p, "rearm") == Phase.MANUAL
    assert Phase.DEADMAN in HUMAN_PHASES and Phase.AUTONOMOUS not in HUMAN_PHASES


def test_illegal_transition_names_what_is_allowed():
    with pytest.raises(IllegalTransition) as e:
        transition(Phase.AUTONOMOUS, "release")
    # The supervisor's moves only: "alert" is the loop's own event, not something to send.
    assert str(e.value).endswith("allowed now: prompt, takeover")


@pytest.mark.parametrize(
    "kw", [{"steer": 1.5}, {"throttle": -0.1}, {"brake": 2}, {"steer": float("nan")}]
)
def test_human_input_is_checked(kw):
    with pytest.raises(ValueError):
        HumanInput(**kw)


def test_controls_many_requesters_one_consumer():
    ev = ControlEvents()
    n = 200

    def spam(i: int) -> None:
        for k in range(n):
            ev.set_input(HumanInput(steer=0.0, throttle=0.5), seq=i * n + k)

    ts = [threading.Thread(target=spam, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    ev.request("takeover")
    for t in ts:
        t.join()
    got = ev.consume()
    assert [e[:2] for e in got.events] == [("takeover", None)]
    assert got.human.throttle == 0.5
    assert ev.consume().events == []  # consumed once
    with pytest.raises(ValueError):
        ev.request("fly")


def _obs():
    w = World(get_route("tiny-00"), seed=0)
    return observe(w, cameras=False)


def test_live_supervisor_drives_by_phase():
    sup = LiveSupervisor(threshold=0.6)
    sup.reset(get_route("tiny-00"))
    obs = _obs()
    low, high = TriggerValue(0.1, 0.0, 0.0, 0.1), TriggerValue(0.9, 0.9, 0.0, 0.0)
    assert sup.step(obs, BRAKE, low) is None and not sup.alert
    assert sup.step(obs, BRAKE, high) is None and sup.alert  # alert only: the policy drives
    # The robot gate's request raises the same alert with T low, and says why.
    assert sup.step(obs, BRAKE, low, "p_to") is None and sup.alert and sup.request == "p_to"
    assert sup.step(obs, BRAKE, low) is None and not sup.alert and sup.request is None
    sup.phase, sup.human = Phase.MANUAL, HumanInput(steer=-0.3, throttle=0.4)
    iv = sup.step(obs, BRAKE, low)
    assert iv.kind == "manual" and iv.action.steer == -0.3 and iv.action.throttle == 0.4
    sup.phase = Phase.DEADMAN
    assert sup.step(obs, BRAKE, low).action == BRAKE
    sup.phase = Phase.PROMPT
    sup.start_prompt("slow down", "slow_down")
    iv = sup.step(obs, BRAKE, low)
    assert iv.kind == "prompt" and iv.prompt == "slow down"
    # A command that is done for the controller at once still holds for PROMPT_MIN_S.
    assert not sup.prompt_done


def test_a_slow_link_caps_manual_speed():
    """Above 300 ms estimated latency, manual driving gets no throttle above the cap (steer and
    brake pass); below it, or unmeasured, the supervisor's action is applied as given."""
    import dataclasses

    from workflow.control import LATENCY_LIMIT_S, LATENCY_SPEED_CAP

    sup = LiveSupervisor()
    sup.reset(get_route("tiny-00"))
    obs = _obs()
    fast = dataclasses.replace(
        obs, motion=dataclasses.replace(obs.motion, speed=LATENCY_SPEED_CAP + 3)
    )
    slow = dataclasses.replace(
        obs, motion=dataclasses.replace(obs.motion, speed=LATENCY_SPEED_CAP - 1)
    )
    low = TriggerValue(0.1, 0.0, 0.0, 0.1)
    sup.phase, sup.human = Phase.MANUAL, HumanInput(steer=0.4, throttle=1.0)
    for lat in (None, LATENCY_LIMIT_S - 0.01):
        sup.latency = lat
        a = sup.step(fast, BRAKE, low).action
        assert (a.steer, a.throttle, a.brake) == (0.4, 1.0, 0.0) and not sup.speed_capped
    sup.latency = LATENCY_LIMIT_S + 0.1
    a = sup.step(fast, BRAKE, low).action
    assert sup.speed_capped and a.throttle == 0.0 and a.brake > 0.0 and a.steer == 0.4
    a = sup.step(slow, BRAKE, low).action  # under the cap: drive on
    assert not sup.speed_capped and a.throttle == 1.0


def test_round_trips_expire():
    ev = ControlEvents()
    assert ev.consume().rtt is None
    ev.report_rtt(0.42)
    assert ev.consume().rtt == 0.42
    with pytest.raises(ValueError):
        ev.report_rtt(-1.0)
