"""Suite evaluation: run routes in parallel processes and aggregate LB-1.0 scores per group.

Suite figures are means of per-route values, per group (long, short, tiny), as the leaderboard
reports them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from sim.routes import GROUPS, parse_route_id, suite_ids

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
        ids = [r.strip() for r in suite.split(",") if r.strip()]
        for rid in ids:
            parse_route_id(rid)
        return ids
    raise KeyError(
        f"unknown suite {suite!r}; use smoke, full, long, short, tiny or route ids (a,b,...)"
    )


def _run_one(args: tuple) -> dict:
    rid, agent, seed, supervisor, budget, agent_kwargs = args
    from sim.agents.base import make_agent
    from sim.episode import run_route
    from sim.supervisors import make_supervisor

    sup = make_supervisor(supervisor, budget, seed) if supervisor else None
    ag = make_agent(agent, seed=seed, **(agent_kwargs or {}))
    return run_route(rid, ag, seed=seed, supervisor=sup).to_json()


def evaluate(
    route_ids: Iterable[str],
    agent: str,
    seed: int = 0,
    workers: int = 1,
    progress: Callable[[dict], None] | None = None,
    supervisor: str | None = None,
    budget: int | None = None,
    agent_kwargs: dict | None = None,
) -> dict:
    """Run every route and return ``{"groups": {g: {ds, rc, is, n}}, "routes": [...]}``."""
    ids = list(route_ids)
    for rid in ids:
        parse_route_id(rid)
    jobs = [(rid, agent, seed, supervisor, budget, agent_kwargs) for rid in ids]
    rows: list[dict] = []
    if workers <= 1:
        for j in jobs:
            r = _run_one(j)
            rows.append(r)
            if progress:
                progress(r)
    else:
        # Each worker is its own process (own GIL); torch/numpy threads are pinned to 1 there.
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with ProcessPoolExecutor(max_workers=workers) as ex:
            futs = [ex.submit(_run_one, j) for j in jobs]
            for f in as_completed(futs):
                r = f.result()
                rows.append(r)
                if progress:
                    progress(r)
    order = {rid: i for i, rid in enumerate(ids)}
    rows.sort(key=lambda r: order[r["route"]])
    return {
        "agent": agent,
        "supervisor": supervisor,
        "budget": budget,
        "seed": seed,
        "groups": aggregate(rows),
        "routes": rows,
    }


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
        }
    return groups
