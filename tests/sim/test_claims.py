"""Claims the README makes about the agents, each checked on a few routes: the grading
random < greedy < weak (README "Agents" and "Measured")."""

from __future__ import annotations

from sim.hil.evaluate import evaluate

ROUTES = ["tiny-00", "tiny-01", "tiny-02", "short-00", "short-01"]


def _mean_ds(agent: str) -> float:
    rows = evaluate(ROUTES, agent, seed=0, workers=1)["routes"]
    return sum(r["ds"] for r in rows) / len(rows)


def test_the_base_agents_are_graded_random_greedy_weak():
    random, greedy, weak = (_mean_ds(a) for a in ("random", "greedy", "weak"))
    # Measured on these routes: about 10 / 63 / 90; the gaps are wide, the order is the claim.
    assert random + 20 < greedy < weak - 10, (random, greedy, weak)
