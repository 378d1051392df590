"""False alarms of the takeover trigger T under the expert, on the full fixed suite.

The expert drives every route of the seed-0 suite (no supervisor). Every frame's T (eq. 3)
is computed exactly as the live loop and the simulated supervisors compute it. An **alarm**
is a rising edge of ``T > threshold`` (default 0.6): the moment a supervisor would be asked
to take over. Under a good driver each one is a false alarm. Reported per group and overall:
alarms per minute of driving, the share of frames over the threshold, T's p95, and which term
dominated at each alarm. Prints a table, writes JSON (default
``results/trigger_false_alarms.json``).

    python bench/trigger_false_alarms.py [--suite full] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def route_stats(job: tuple[str, float]) -> dict:
    rid, thr = job
    import numpy as np

    from sim.agents import make_agent
    from sim.hil import trigger
    from sim.world.core import World, observe

    w = World(rid)
    ag = make_agent("expert")
    ag.reset(w.route)
    Ts, terms = [], []
    while not w.done:
        o = observe(w, privileged=True)
        tv = trigger.from_plan(o.plan, w.ego.speed)
        Ts.append(tv.T)
        terms.append((tv.obstacle, tv.path, tv.state))
        w.step(ag.act(o))
    T = np.array(Ts)
    over = thr < T
    onsets = np.flatnonzero(over & ~np.concatenate([[False], over[:-1]]))
    names = ("obstacle", "path", "state")
    causes = [names[int(np.argmax(terms[i]))] for i in onsets]
    return {
        "route": rid,
        "frames": len(T),
        "minutes": len(T) / 15.0 / 60.0,
        "alarms": len(onsets),
        "frames_over": int(over.sum()),
        "T_p95": float(np.percentile(T, 95)),
        "causes": causes,
        "ds": round(w.score.ds, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="full")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threshold", type=float, default=None)
    ap.add_argument("--out", default="results/trigger_false_alarms.json")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    import numpy as np
    from tqdm import tqdm

    from sim.hil import trigger
    from sim.hil.evaluate import resolve_suite
    from sim.jobs import effective_workers, install_stop_handlers, run_pool
    from sim.road.routes import parse_route_id

    install_stop_handlers()
    thr = args.threshold or trigger.DEFAULT_THRESHOLD
    ids = resolve_suite(args.suite)
    t0 = time.monotonic()
    with tqdm(total=len(ids), desc="expert", unit="route") as bar:
        rows = run_pool(
            route_stats,
            [(rid, thr) for rid in ids],
            effective_workers(args.workers, len(ids)),
            on_result=lambda r: bar.update(1),
            label=lambda j: j[0],
        )
    rows.sort(key=lambda r: ids.index(r["route"]))

    def agg(sel: list[dict]) -> dict:
        mins = sum(r["minutes"] for r in sel)
        frames = sum(r["frames"] for r in sel)
        causes: dict[str, int] = {}
        for r in sel:
            for c in r["causes"]:
                causes[c] = causes.get(c, 0) + 1
        return {
            "routes": len(sel),
            "minutes": round(mins, 1),
            "alarms": sum(r["alarms"] for r in sel),
            "alarms_per_min": round(sum(r["alarms"] for r in sel) / max(mins, 1e-9), 3),
            "frames_over_pct": round(100 * sum(r["frames_over"] for r in sel) / max(frames, 1), 2),
            "T_p95_median": round(float(np.median([r["T_p95"] for r in sel])), 3),
            "routes_without_alarm": sum(1 for r in sel if r["alarms"] == 0),
            "causes": causes,
            "expert_ds": round(float(np.mean([r["ds"] for r in sel])), 1),
        }

    groups = {}
    for g in ("long", "short", "tiny"):
        sel = [r for r in rows if parse_route_id(r["route"])[1] == g]
        if sel:
            groups[g] = agg(sel)
    res = {
        "threshold": thr,
        "suite": args.suite,
        "wall_s": round(time.monotonic() - t0, 1),
        "all": agg(rows),
        "groups": groups,
        "routes": rows,
    }
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"T > {thr} under the expert ({args.suite} suite, seed 0)")
    for col in (
        "group",
        "routes",
        "minutes",
        "alarms",
        "per min",
        "% frames over",
        "p95 T (median)",
        "causes",
    ):
        t.add_column(col)
    for g, v in [*groups.items(), ("all", res["all"])]:
        t.add_row(
            g, str(v["routes"]), str(v["minutes"]), str(v["alarms"]), f"{v['alarms_per_min']:.3f}",
            f"{v['frames_over_pct']:.2f}", f"{v['T_p95_median']:.3f}", json.dumps(v["causes"]),
        )  # fmt: skip
    Console(width=160).print(t)
    out = ROOT / args.out if not Path(args.out).is_absolute() else Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
