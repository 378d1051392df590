"""Headless rollout speed: steps/s and real-time factor with 1 and 2 worker processes.

Runs the same routes with the same agent through :func:`sim.hil.evaluate.evaluate` with 1 and then 2
workers. Real-time factor = simulated seconds / wall seconds (15 Hz control). Prints a table and
writes results/eval_speed.json. Run on an otherwise idle machine.

Run: .venv/bin/python bench/eval_speed.py [--agent strong] [--routes short-00,...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sim.hil.evaluate import evaluate
from sim.road.routes import suite_ids


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agent", default="expert")
    ap.add_argument("--routes", default=",".join(suite_ids(0, ("short",))[:8]))
    ap.add_argument("--out", default="results/eval_speed.json")
    args = ap.parse_args()
    ids = args.routes.split(",")
    rows = []
    print(
        f"{'workers':>7} {'steps':>7} {'wall s':>7} {'steps/s':>8} {'x real time':>11} {'per core':>9}"
    )
    for workers in (1, 2):
        t = time.perf_counter()
        res = evaluate(ids, args.agent, workers=workers)
        wall = time.perf_counter() - t
        steps = sum(r["steps"] for r in res["routes"])
        sim_s = sum(r["duration_s"] for r in res["routes"])
        rows.append(
            {
                "workers": workers,
                "steps": steps,
                "wall_s": round(wall, 2),
                "steps_per_s": round(steps / wall, 1),
                "realtime_factor": round(sim_s / wall, 2),
                "realtime_factor_per_core": round(sim_s / wall / workers, 2),
            }
        )
        r = rows[-1]
        print(
            f"{workers:>7} {steps:>7} {wall:>7.1f} {r['steps_per_s']:>8.1f} {r['realtime_factor']:>11.1f} "
            f"{r['realtime_factor_per_core']:>9.1f}"
        )
    scaling = rows[1]["steps_per_s"] / rows[0]["steps_per_s"]
    print(f"scaling 1 -> 2 workers: {scaling:.2f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "bench": "eval_speed",
                "agent": args.agent,
                "routes": ids,
                "rows": rows,
                "scaling": round(scaling, 3),
            },
            indent=2,
        )
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
