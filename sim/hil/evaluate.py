"""Suite evaluation: run routes in parallel processes and aggregate LB-1.0 scores per group.

Suite figures are means of per-route values, per group (long, short, tiny), as the leaderboard
reports them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from sim.hil.fusion import FusionConfig
from sim.hil.gate import RobotGate
from sim.jobs import effective_workers, run_pool
from sim.road.routes import GROUPS, parse_route_id, route_id, suite_ids

SMOKE = ("long-00", "long-01", "short-00", "short-01", "tiny-00", "tiny-01")
"""The fixed smoke subset: 2 routes per group."""


def resolve_suite(suite: str, seed: int = 0) -> list[str]:
    """Route ids of ``smoke``, ``full``, one group (``long``/``short``/``tiny``, optionally drawn
    from another seed) or an explicit comma-separated list of route ids. Raises ``KeyError`` for
    unknown suites or routes."""
    if suite == "full":
        return suite_ids(seed)
    if suite in GROUPS:
        return suite_ids(seed, (suite,))
    if suite == "smoke":
        return [rid if seed == 0 else f"s{seed}/{rid}" for rid in SMOKE]
    if "-" in suite:  # an explicit comma-separated list of route ids
        # Canonical ids ('s007/long-00' -> 's7/long-00'), so one route is stored under one name.
        return [route_id(*parse_route_id(r)) for r in suite.split(",") if r.strip()]
    raise KeyError(
        f"unknown suite {suite!r}; use smoke, full, long, short, tiny or route ids (a,b,...)"
    )


def _run_one(args: tuple) -> dict:
    rid, agent, seed, supervisor, budget, agent_kwargs, policy, gate, attention, fusion = args
    from sim.agents.base import make_agent, make_policy
    from sim.hil.episode import EpisodeStopped, run_route
    from sim.hil.supervisors import make_supervisor
    from sim.jobs import stop_requested

    sup = make_supervisor(supervisor, budget, seed, attention=attention) if supervisor else None
    ag = make_agent(agent, seed=seed, **(agent_kwargs or {}))
    pol = make_policy(policy[0], **policy[1]) if policy else None
    try:
        return run_route(
            rid,
            ag,
            seed=seed,
            supervisor=sup,
            stop=stop_requested(),
            policy=pol,
            gate=gate,
            fusion=fusion,
        ).to_json()
    except EpisodeStopped:
        return None  # stopped: an unfinished drive is not a score


def evaluate(
    route_ids: Iterable[str],
    agent: str,
    seed: int = 0,
    workers: int = 1,
    progress: Callable[[dict], None] | None = None,
    supervisor: str | None = None,
    budget: int | None = None,
    agent_kwargs: dict | None = None,
    policy: tuple[str, dict] | None = None,
    gate: RobotGate | None = None,
    attention: str = "watch",
    fusion: FusionConfig | None = None,
    backend: str = "local",
) -> dict:
    """Run every route and return ``{"groups": {g: {ds, rc, is, n}}, "routes": [...]}``.
    ``policy`` = (name, kwargs) of the ``hilobc.policies`` entry points (``sim.agents.base.make_policy``) drives beside the agent
    through eq. 4 (the groups then also report the mean P_to and the share of frames with
    P_to > 0.5). ``gate`` lets the policy request takeovers (``sim.hil.gate``) and
    ``attention`` says what the supervisor acts on (``sim.hil.supervisors.ATTENTION``);
    ``fusion`` overrides the arbitration (``sim.hil.fusion``; default: the model's own);
    ``backend`` is ``sim.jobs``' (``local`` processes or ``ray`` tasks)."""
    from sim.hil.supervisors import ATTENTION

    if attention not in ATTENTION:
        raise ValueError(f"attention must be one of {ATTENTION}, got {attention!r}")
    ids = list(route_ids)
    for rid in ids:
        parse_route_id(rid)
    jobs = [
        (rid, agent, seed, supervisor, budget, agent_kwargs, policy, gate, attention, fusion)
        for rid in ids
    ]
    # Each worker is its own process (own GIL), with torch/numpy pinned to 1 thread there;
    # a signal stops them all (sim/jobs.py).
    rows = run_pool(
        _run_one,
        jobs,
        effective_workers(workers, len(jobs)),
        on_result=progress,
        label=lambda j: j[0],
        backend=backend,
    )
    order = {rid: i for i, rid in enumerate(ids)}
    rows.sort(key=lambda r: order[r["route"]])
    return {
        "agent": agent,
        "supervisor": supervisor,
        "attention": attention if supervisor else None,
        "gate": gate.to_json() if gate is not None else None,
        "fusion": fusion.to_json() if fusion is not None else None,
        "budget": budget,
        "seed": seed,
        "groups": aggregate(rows),
        "routes": rows,
    }


def _by_kind(rows: list[dict]) -> dict[str, int]:
    """Infractions of ``rows`` counted by kind (``collision_vehicle``, ``red_light``, ...)."""
    out: dict[str, int] = {}
    for r in rows:
        for inf in r.get("infractions", ()):
            out[inf["type"]] = out.get(inf["type"], 0) + 1
    return dict(sorted(out.items()))


def aggregate(rows: list[dict]) -> dict:
    """Mean DS/RC/IS per group (mean of per-route values)."""
    groups: dict[str, dict] = {}
    for g in GROUPS:
        sel = [r for r in rows if parse_route_id(r["route"])[1] == g]
        if not sel:
            continue
        groups[g] = {
            "ds": round(float(np.mean([r["ds"] for r in sel])), 2),
            "rc": round(float(np.mean([r["rc"] for r in sel])), 2),
            "is": round(float(np.mean([r["is"] for r in sel])), 3),
            "n": len(sel),
            "intervention_frames": sum(r["interventions"]["frames"] for r in sel),
            "requests": sum(r.get("requests", 0) for r in sel),
            "infractions": _by_kind(sel),
        }
        if all(r.get("p_to_mean") is not None for r in sel):
            groups[g]["p_to_mean"] = round(float(np.mean([r["p_to_mean"] for r in sel])), 4)
            groups[g]["p_to_high"] = round(float(np.mean([r["p_to_high"] for r in sel])), 4)
            if all(r.get("mobc_share") is not None for r in sel):
                groups[g]["mobc_share"] = round(float(np.mean([r["mobc_share"] for r in sel])), 4)
            if all(r.get("side_yields") is not None for r in sel):
                groups[g]["side_yields"] = sum(r["side_yields"] for r in sel)
        if sel and all(r.get("uncertainty_mean") is not None for r in sel):
            groups[g]["uncertainty_mean"] = round(
                float(np.mean([r["uncertainty_mean"] for r in sel])), 5
            )
    return groups
