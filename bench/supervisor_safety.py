"""How safely does a simulated supervisor drive? Base agents under supervision, collisions split
by who was driving.

For each base agent, runs the suite with the simulated supervisor (no learned policy) and counts:
DS / RC / IS per group, the share of intervention frames, and the collisions that happened while
the supervisor drove (the colliding frame, or the 15 frames before it, inside an intervention:
a release just before contact is the supervisor's doing too) against those under the base agent.
The supervised ceiling of issue "learn" is this bench on the fixed seed-0 suite; develop on
another seed (``--seed 5``) so the supervisor is never tuned on the evaluation suite.

Prints a table and writes JSON (``results/supervisor_safety.json``).

    python bench/supervisor_safety.py [--agents weak,medium,strong] [--suite full] [--seed 0]
                                      [--supervisor experienced] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLAME_FRAMES = 15
"""A collision this many frames after a release still counts as the supervisor's [frames]."""


def split_collisions(route: dict) -> tuple[int, int]:
    """(collisions while or just after the supervisor drove, collisions under the agent)."""
    iv = set(route["interventions"]["frame_list"])
    sup = base = 0
    for inf in route["infractions"]:
        if not inf["type"].startswith("collision"):
            continue
        f = inf["frame"]
        if any(f - k in iv for k in range(BLAME_FRAMES + 1)):
            sup += 1
        else:
            base += 1
    return sup, base


def run(agent: str, suite: str, seed: int, supervisor: str, workers: int) -> dict:
    from sim.hil.evaluate import evaluate, resolve_suite

    t0 = time.perf_counter()
    out = evaluate(resolve_suite(suite, seed), agent, seed=seed, workers=workers,
                   supervisor=supervisor)  # fmt: skip
    rows = out["routes"]
    sup = sum(split_collisions(r)[0] for r in rows)
    base = sum(split_collisions(r)[1] for r in rows)
    frames = sum(r["steps"] for r in rows)
    iv = sum(r["interventions"]["frames"] for r in rows)
    return {
        "agent": agent,
        "supervisor": supervisor,
        "suite": suite,
        "seed": seed,
        "groups": out["groups"],
        "collisions_supervisor": sup,
        "collisions_agent": base,
        "intervention_rate": round(iv / max(frames, 1), 4),
        "wall_s": round(time.perf_counter() - t0, 1),
        "routes": [
            {k: r[k] for k in ("route", "ds", "rc", "is", "infractions", "steps")}
            | {"collisions_supervisor": split_collisions(r)[0]}
            for r in rows
        ],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", default="weak,medium,strong")
    ap.add_argument("--suite", default="full")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--supervisor", default="experienced")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "results" / "supervisor_safety.json"))
    args = ap.parse_args()
    res = [run(a, args.suite, args.seed, args.supervisor, args.workers)
           for a in args.agents.split(",")]  # fmt: skip
    print(f"\nsupervisor {args.supervisor}, suite {args.suite}, seed {args.seed}")
    print(
        "| agent | long DS | short DS | tiny DS | intervention rate | collisions (supervisor / agent) | wall [s] |"
    )  # noqa: E501
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in res:
        g = r["groups"]
        ds = [f"{g[k]['ds']:.1f}" if k in g else "-" for k in ("long", "short", "tiny")]
        print(f"| {r['agent']} | {' | '.join(ds)} | {100 * r['intervention_rate']:.1f} % | "
              f"{r['collisions_supervisor']} / {r['collisions_agent']} | {r['wall_s']} |")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
