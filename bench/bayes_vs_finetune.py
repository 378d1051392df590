"""Full retraining vs fine-tuning vs the Bayesian update, on the same D_EH.

From one database that holds D_Init, a simulated supervisor's deployments (D_IA, D_Dep) and
an active pi_opt (by default a copy of ``results/loop/weak.db``, left by
``bench/loop_gain.py``: the weak agent, the experienced supervisor, two smoke rounds), one
round in each mode, each from the same pi_opt (candidates are registered, never promoted, so
every mode sees the same D_EH and the same starting model):

* ``full``: MOBC from scratch on D_EH; ``finetune``: gradient descent on every weight from
  pi_opt; ``bayes``: the latent expert + SGVB update of pi_opt's last layers
  (``trainer.bayes``).

Reported per mode: validation DA (the round's), DS / RC / IS of weak + the candidate through
eq. 4 on the evaluation routes (``--suite``, default the 16 tiny routes of the seed-0 suite),
**forgetting**: DS on routes covered only by D_Init (expert drives, no supervised deployment
there) for pi_opt and for the candidate, the mean uncertainty (bayes), and the wall time of the
round. Prints a table and writes results/bayes_vs_finetune.json.

    python bench/bayes_vs_finetune.py [--db results/loop/weak.db] [--suite tiny]
                                      [--forget 8] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _eval(ids: list[str], agent: str, policy, workers: int) -> dict:
    from sim.hil.evaluate import evaluate

    out = evaluate(ids, agent, seed=0, workers=workers, policy=policy)
    rs = out["routes"]
    n = max(len(rs), 1)
    unc = [r["uncertainty_mean"] for r in rs if r.get("uncertainty_mean") is not None]
    return {
        "ds": round(sum(r["ds"] for r in rs) / n, 2),
        "rc": round(sum(r["rc"] for r in rs) / n, 2),
        "is": round(sum(r["is"] for r in rs) / n, 3),
        "routes": len(rs),
        "uncertainty_mean": round(sum(unc) / len(unc), 5) if unc else None,
    }


def _init_only_routes(engine, k: int) -> list[str]:
    from sqlalchemy import select

    from storage.models import Episode

    with engine.connect() as c:
        init = {r for (r,) in c.execute(select(Episode.route).where(
            Episode.agent == "expert", Episode.supervisor.is_(None))).all()}  # fmt: skip
        dep = {r for (r,) in c.execute(select(Episode.route).where(
            Episode.supervisor.is_not(None))).all()}  # fmt: skip
    only = sorted(
        init - dep, key=lambda r: (not r.startswith("tiny"), not r.startswith("short"), r)
    )
    return only[:k]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default=str(ROOT / "results/loop/weak.db"))
    ap.add_argument("--agent", default="weak")
    ap.add_argument("--suite", default="tiny")
    ap.add_argument("--forget", type=int, default=8, help="D_Init-only routes to score")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--modes", default="full,finetune,bayes")
    ap.add_argument("--keep", action="store_true", help="keep the working copy of the database")
    args = ap.parse_args()

    import torch

    from sim.hil.evaluate import resolve_suite
    from storage import registry
    from storage.schema import open_database
    from workflow.training import run_training
    from workflow.validation import policy_of

    torch.set_num_threads(2)
    work = Path(tempfile.mkdtemp(prefix="hilobc-bvf-"))
    db = work / "bvf.db"
    print(f"copying {args.db} -> {db}")
    shutil.copy(args.db, db)
    url = f"sqlite:///{db}"
    from storage.engine import make_engine
    from storage.migrate import upgrade

    upgrade(make_engine(url))  # the working copy may predate the newest migrations
    engine = open_database(url)
    opt = registry.active(engine)
    if opt is None:
        raise SystemExit(f"{args.db} has no active model")
    ids = resolve_suite(args.suite, 0)
    forget = _init_only_routes(engine, args.forget)
    print(f"pi_opt v{opt.id}; evaluation: {len(ids)} routes ({args.suite}); "
          f"D_Init-only routes: {', '.join(forget) or 'none'}")  # fmt: skip
    t0 = time.monotonic()
    before = {"eval": _eval(ids, args.agent, policy_of(opt), args.workers),
              "forget": _eval(forget, args.agent, policy_of(opt), args.workers) if forget else None}  # fmt: skip
    print(f"pi_opt: eval DS {before['eval']['ds']:.1f}"
          + (f", D_Init-only DS {before['forget']['ds']:.1f}" if forget else "")
          + f" ({time.monotonic() - t0:.0f} s)")  # fmt: skip
    results = {}
    for mode in args.modes.split(","):
        t = time.monotonic()
        out = run_training(url, scale="smoke", init="active", out_dir=str(work / "models"),
                           role="candidate", mode=mode, progress=False, trigger="request",
                           extra={"bench": "bayes_vs_finetune"})  # fmt: skip
        wall = time.monotonic() - t
        rec = next(r for r in registry.list_versions(engine) if r.id == out["model_version"])
        last = out["history"][-1]
        row = {
            "model_version": rec.id, "round_wall_s": round(wall, 1), "val_da": last.get("val_da"),
            "val_action_error": last.get("val_action_error"),
            "eval": _eval(ids, args.agent, policy_of(rec), args.workers),
            "forget": _eval(forget, args.agent, policy_of(rec), args.workers) if forget else None,
            "bayes": {k: v for k, v in (out.get("bayes") or {}).items() if k not in ("history", "adapted")} or None,
        }  # fmt: skip
        results[mode] = row
        print(f"{mode}: round {wall:.0f} s, val DA {row['val_da']}, eval DS {row['eval']['ds']:.1f}"
              + (f", D_Init-only DS {row['forget']['ds']:.1f}" if forget else ""))  # fmt: skip
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"{args.agent} + MOBC after one round from pi_opt v{opt.id} ({args.suite} routes)"
    )
    for c in ("mode", "round wall s", "val DA %", "eval DS", "RC", "IS", "D_Init-only DS",
              "uncertainty"):  # fmt: skip
        t.add_column(c)

    def f(v, d=1):
        return "-" if v is None else f"{v:.{d}f}"

    t.add_row("pi_opt (before)", "-", "-", f(before["eval"]["ds"]), f(before["eval"]["rc"]),
              f(before["eval"]["is"], 3), f(before["forget"]["ds"]) if forget else "-", "-")  # fmt: skip
    for mode, r in results.items():
        t.add_row(mode, f(r["round_wall_s"], 0), f(r["val_da"]), f(r["eval"]["ds"]),
                  f(r["eval"]["rc"]), f(r["eval"]["is"], 3),
                  f(r["forget"]["ds"]) if forget else "-", f(r["eval"]["uncertainty_mean"], 4))  # fmt: skip
    Console().print(t)
    res = {"bench": "bayes_vs_finetune", "db": args.db, "agent": args.agent, "suite": args.suite,
           "pi_opt": opt.id, "eval_routes": ids, "d_init_only_routes": forget, "before": before,
           "modes": results}  # fmt: skip
    out_path = ROOT / "results/bayes_vs_finetune.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(res, indent=2))
    print(f"wrote {out_path}")
    engine.dispose()
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
