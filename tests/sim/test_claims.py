"""Claims the README makes, each checked on a few routes: the grading random < greedy < weak
(README "Agents" and "Measured"), a supervisor called in by the rule needs fewer frames than one
watching ("robot gate"), and the shipped pi_0 beats greedy ("Learned pi_0")."""

from __future__ import annotations

import pytest

from sim.hil.evaluate import evaluate

ROUTES = ["tiny-00", "tiny-01", "tiny-02", "short-00", "short-01"]


def _mean_ds(agent: str) -> float:
    rows = evaluate(ROUTES, agent, seed=0, workers=1)["routes"]
    return sum(r["ds"] for r in rows) / len(rows)


@pytest.mark.slow  # three agents on the routes, ~33 s: kept out of the 3-minute fast tier
def test_the_base_agents_are_graded_random_greedy_weak():
    random, greedy, weak = (_mean_ds(a) for a in ("random", "greedy", "weak"))
    # Measured on these routes: about 10 / 63 / 90; the gaps are wide, the order is the claim.
    assert random + 20 < greedy < weak - 10, (random, greedy, weak)


GATE_ROUTES = ["tiny-00", "short-00"]


def _iv_frames(attention: str) -> tuple[int, float]:
    out = evaluate(GATE_ROUTES, "weak", seed=0, workers=1, supervisor="experienced",
                   attention=attention)  # fmt: skip
    rows = out["routes"]
    return sum(r["interventions"]["frames"] for r in rows), sum(r["ds"] for r in rows) / len(rows)


@pytest.mark.slow  # four supervised drives, ~17 s: kept out of the 3-minute fast tier
def test_a_supervisor_called_by_the_rule_needs_fewer_frames_than_one_watching():
    """README "robot gate": called in only by the trigger T (``attention="requests"``), the
    experienced supervisor takes over for fewer frames than when it watches every frame, on
    the same route pair and traffic, without losing the route (the P_to gate adds its calls on
    top; its figure needs a trained candidate: ``bench/robot_gate.py``)."""
    watch, ds_w = _iv_frames("watch")
    called, ds_c = _iv_frames("requests")
    assert watch > 0, "the watcher never took over: the pair shows nothing"
    assert called < watch, (called, watch)  # measured: 131 vs 142 frames, the same DS 68.0
    assert ds_c > 0.5 * ds_w, (ds_c, ds_w)


@pytest.mark.slow  # pi_0 with its cameras on 8 routes
def test_the_shipped_pi0_alone_beats_greedy_on_tiny_routes():
    """README "Learned pi_0": above greedy in every group of the suite. Checked on the first 8
    tiny routes of the suite (declared up front, not picked: on tiny-00..02 alone greedy is
    ahead, the mean over 8 is the claim's scale)."""
    from trainer.agent import resolve_model

    ids = [f"tiny-{i:02d}" for i in range(8)]
    g = evaluate(ids, "greedy", seed=0, workers=2)["groups"]["tiny"]["ds"]
    p = evaluate(ids, "learned", seed=0, workers=2,
                 agent_kwargs={"model": resolve_model("pi0").path})["groups"]["tiny"]["ds"]  # fmt: skip
    assert p > g, (p, g)
