"""Is MOBC's epistemic uncertainty higher out of distribution? Measured on a real Bayesian
candidate, with both estimates (trainer.bayes): the action head's covariance (what the policy
reports) and the mean-field spreads alone.

The candidate: one ``bayes`` round from the active pi_opt of a copy of ``results/loop/weak.db``
(``bench/loop_gain.py``'s database: pi_0 on D_Init, which covers all 16 suite conditions, then
two smoke rounds with the weak agent and the experienced supervisor), or ``--model``.

Frame sets, each the weak agent under the experienced supervisor for ``--frames`` frames on
each route (the process that recorded D_EH; the policy only watches, so every set sees the
same drive):

* ``D_EH routes``: routes whose deployments are in D_EH, under their own conditions;
* the same scenes under each weather x daylight **absent from the suite** (the 5 of 21 that
  neither D_Init nor any deployment has);
* the same scenes with every camera showing noise / black, and with route targets 3x farther;
* routes nowhere in the data (route seed 1).

Prints a table (mean uncertainty, and the ratio to ``D_EH routes``) and writes
results/uncertainty_ood.json.

    python bench/uncertainty_ood.py [--db results/loop/weak.db] [--model CKPT] [--frames 150]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # bench._candidate, when run as a script


def _frames(rid: str, n: int, cond=None) -> list:
    from sim.hil.episode import EpisodeSession
    from sim.hil.supervisors import make_supervisor
    from sim.road.routes import get_route

    r = get_route(rid)
    if cond is not None:
        r = replace(r, spec=replace(r.spec, condition=cond))
    s = EpisodeSession(r, "weak", supervisor=make_supervisor("experienced"), cameras=True,
                       max_steps=n)  # fmt: skip
    return [(rec.observation.cameras.views(), rec.observation.motion.as_vector(),
             np.asarray(rec.observation.plan.targets, np.float32)) for rec in iter(s.step, None)]  # fmt: skip


def _uncertainty(policy, episodes: list[list]) -> tuple[float, float]:
    """Mean uncertainty over the frames: (head covariance, mean-field spreads alone)."""
    out = []
    cov = policy.model.head_covariance
    for use in (cov, None):
        policy.model.head_covariance = use
        us = []
        for ep in episodes:
            policy.reset()
            us += [policy.act_arrays(v, m, t)[2] for v, m, t in ep]
        out.append(float(np.mean(us)))
    policy.model.head_covariance = cov
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default=str(ROOT / "results/loop/weak.db"))
    ap.add_argument("--model", default=None, help="a MOBC checkpoint with a posterior")
    ap.add_argument("--frames", type=int, default=150)
    args = ap.parse_args()

    import torch

    from sim.world.conditions import CONDITIONS, DAYLIGHTS, WEATHERS, Condition
    from trainer.agent import policy as load_policy

    torch.set_num_threads(2)
    work = Path(tempfile.mkdtemp(prefix="hilobc-ood-"))
    try:
        if args.model is None:
            from bench._candidate import bayes_candidate

            (_, kw), desc = bayes_candidate(args.db, work)
        else:
            kw, desc = {"path": args.model}, args.model
        pol = load_policy(**kw)
        if pol.model.posterior_std is None:
            raise SystemExit(f"{kw['path']} has no posterior (train it with --mode bayes)")
        seen_routes = ["s3/tiny-00", "s3/tiny-01", "s3/short-00"]
        unseen_conds = [Condition(w, d) for w in WEATHERS for d in DAYLIGHTS
                        if Condition(w, d) not in CONDITIONS]  # fmt: skip
        base = [_frames(r, args.frames) for r in seen_routes]
        rng = np.random.default_rng(0)
        sets: dict[str, list[list]] = {"D_EH routes": base}
        for c in unseen_conds:
            sets[f"{c.name} (unseen)"] = [_frames(r, args.frames, c) for r in seen_routes]
        sets["noise on every camera"] = [
            [(tuple(rng.integers(0, 256, v.shape, dtype=np.uint8) for v in vs), m, t)
             for vs, m, t in ep] for ep in base]  # fmt: skip
        sets["black cameras"] = [[(tuple(np.zeros_like(v) for v in vs), m, t) for vs, m, t in ep]
                                 for ep in base]  # fmt: skip
        sets["route targets 3x farther"] = [[(vs, m, t * 3.0) for vs, m, t in ep] for ep in base]
        sets["routes nowhere in the data"] = [
            _frames(f"s1/tiny-0{i}", args.frames) for i in range(3)
        ]
        rows = {}
        for name, eps in sets.items():
            u_cov, u_mf = _uncertainty(pol, eps)
            rows[name] = {"covariance": round(u_cov, 5), "mean_field": round(u_mf, 5),
                          "frames": sum(len(e) for e in eps)}  # fmt: skip
            print(f"{name}: {u_cov:.5f} (mean-field {u_mf:.5f})")
        b = rows["D_EH routes"]
        for r in rows.values():
            r["ratio_covariance"] = round(r["covariance"] / b["covariance"], 3)
            r["ratio_mean_field"] = round(r["mean_field"] / b["mean_field"], 3)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"MOBC epistemic uncertainty ({desc})")
    for c in ("frames", "head covariance", "x D_EH", "mean-field", "x D_EH "):
        t.add_column(c)
    t.add_column("frame set", justify="left")
    for name, r in rows.items():
        t.add_row(str(r["frames"]), f"{r['covariance']:.4f}", f"{r['ratio_covariance']:.2f}",
                  f"{r['mean_field']:.4f}", f"{r['ratio_mean_field']:.2f}", name)  # fmt: skip
    Console(width=160).print(t)
    out = ROOT / "results/uncertainty_ood.json"
    out.write_text(json.dumps({"bench": "uncertainty_ood", "model": desc, "routes": seen_routes,
                               "sets": rows}, indent=2))  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
