"""Robot-gated intervention vs the rule trigger alone: supervisor effort and driving score.

The weak agent + a MOBC with a posterior (by default one ``bayes`` round from the active pi_opt
of a copy of ``results/loop/weak.db``, ``bench/loop_gain.py``'s database) drive routes that
neither trained on (the tiny routes drawn with route seed 1; traffic seed 0) under a simulated
experienced supervisor, in these arms:

* ``watch``: the paper's human-gated supervision: the supervisor watches every frame and acts
  on its own foresight and on T over its threshold;
* ``rule``: robot-gated by the rule trigger alone: the supervisor looks only when T exceeds its
  threshold (and 2 s after), and takes over on what it then sees;
* ``rule + P_to > p`` / ``rule + unc > u``: the same, and MOBC's own signals request a
  takeover too (``sim.hil.gate``).

Reported per arm: DS / RC / IS, the supervisor's intervention frames (its control effort),
takeovers, infractions, infractions per 100 intervention frames, the robot's requests, the cut
in intervention frames against ``watch``, and the share of frames the supervisor had to look
at the scene (its attention: 100 % when it watches; called in, it looks for 2 s after a call). Prints a table and writes results/robot_gate.json.

    python bench/robot_gate.py [--db results/loop/weak.db] [--model CKPT] [--routes 16]
                               [--p-to 0.3,0.35] [--unc 0.055,0.06] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench._candidate, when run as a script


def _arm(ids, agent, policy, supervisor, attention, gate, workers, seed=0) -> dict:
    from sim.hil.evaluate import evaluate

    t = time.monotonic()
    out = evaluate(ids, agent, seed=seed, workers=workers, policy=policy,
                   supervisor=supervisor, attention=attention, gate=gate)  # fmt: skip
    rs = out["routes"]
    n = max(len(rs), 1)
    frames = sum(r["interventions"]["frames"] for r in rs)
    infr = sum(len(r["infractions"]) for r in rs)
    return {
        "attention": attention,
        "gate": gate.to_json() if gate is not None else None,
        "ds": round(sum(r["ds"] for r in rs) / n, 2),
        "rc": round(sum(r["rc"] for r in rs) / n, 2),
        "is": round(sum(r["is"] for r in rs) / n, 3),
        "intervention_frames": frames,
        "takeovers": sum(r["interventions"]["count"] for r in rs),
        "infractions": infr,
        "infractions_per_100_frames": round(100 * infr / frames, 2) if frames else None,
        "attended_frames": sum(r.get("attended_frames") or 0 for r in rs),
        "requests": sum(r.get("requests", 0) for r in rs),
        "request_frames": sum(r.get("request_frames", 0) for r in rs),
        "frames": sum(r["steps"] for r in rs),
        "wall_s": round(time.monotonic() - t, 1),
        "routes": {
            r["route"]: {
                "ds": r["ds"],
                "iv_frames": r["interventions"]["frames"],
                "requests": r.get("requests", 0),
            }
            for r in rs
        },  # fmt: skip
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default=str(ROOT / "results/loop/weak.db"))
    ap.add_argument("--model", default=None, help="a MOBC checkpoint (default: a bayes round)")
    ap.add_argument("--agent", default="weak")
    ap.add_argument("--supervisor", default="experienced")
    ap.add_argument("--routes", type=int, default=16, help="tiny routes of route seed 1")
    ap.add_argument("--p-to", default="0.3,0.35", help="P_to thresholds to try")
    ap.add_argument("--unc", default="0.055,0.06", help="uncertainty thresholds to try")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="traffic seed of the episodes")
    ap.add_argument("--out", default=str(ROOT / "results/robot_gate.json"))
    args = ap.parse_args()

    import torch

    from sim.hil.evaluate import resolve_suite
    from sim.hil.gate import RobotGate

    torch.set_num_threads(2)
    work = Path(tempfile.mkdtemp(prefix="hilobc-gate-"))
    try:
        if args.model is None:
            from bench._candidate import bayes_candidate

            policy, model_desc = bayes_candidate(args.db, work)
        else:
            policy = ("mobc", {"path": args.model})
            model_desc = args.model
        ids = resolve_suite("tiny", 1)[: args.routes]
        print(f"model: {model_desc}; routes: {', '.join(ids)}")
        arms: list[tuple[str, str, RobotGate | None]] = [("watch", "watch", None),
                                                         ("rule", "requests", None)]  # fmt: skip
        arms += [(f"rule + P_to > {p}", "requests", RobotGate(p_to=float(p)))
                 for p in args.p_to.split(",") if p]  # fmt: skip
        arms += [(f"rule + unc > {u}", "requests", RobotGate(uncertainty=float(u)))
                 for u in args.unc.split(",") if u]  # fmt: skip
        results = {}
        for name, attention, gate in arms:
            r = _arm(ids, args.agent, policy, args.supervisor, attention, gate, args.workers,
                     args.seed)  # fmt: skip
            results[name] = r
            print(f"{name}: DS {r['ds']:.1f}, {r['intervention_frames']} intervention frames, "
                  f"{r['infractions']} infractions, {r['requests']} requests ({r['wall_s']:.0f} s)")  # fmt: skip
        base = results["watch"]["intervention_frames"]
        for r in results.values():
            f = r["intervention_frames"]
            r["frames_cut_vs_watch_pct"] = round(100 * (1 - f / base), 1) if base else None
            r["attention_share_pct"] = round(100 * r["attended_frames"] / max(r["frames"], 1), 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"{args.agent} + MOBC + {args.supervisor} supervisor on {len(ids)} unseen tiny "
        f"routes, traffic seed {args.seed}"
    )
    for c in ("arm", "DS", "RC", "IS", "intervention frames", "cut vs watch", "takeovers",
              "infractions", "infr. / 100 iv frames", "robot requests", "attended"):  # fmt: skip
        t.add_column(c)

    def f(v, d=1):
        return "-" if v is None else f"{v:.{d}f}"

    for name, r in results.items():
        t.add_row(name, f(r["ds"]), f(r["rc"]), f(r["is"], 3), str(r["intervention_frames"]),
                  f(r["frames_cut_vs_watch_pct"]) + " %", str(r["takeovers"]),
                  str(r["infractions"]), f(r["infractions_per_100_frames"], 2), str(r["requests"]),
                  f(r["attention_share_pct"]) + " %")  # fmt: skip
    Console(width=200).print(t)
    res = {"bench": "robot_gate", "db": args.db, "model": model_desc, "agent": args.agent,
           "supervisor": args.supervisor, "seed": args.seed, "routes": ids, "arms": results}  # fmt: skip
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(res, indent=2))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
