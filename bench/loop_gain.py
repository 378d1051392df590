"""Does the loop lift each base agent? Base alone vs base + MOBC after R online rounds.

For each base agent (weak, medium, strong by default), in its own database:

1. the base alone on the evaluation suite (the fixed seed-0 suite; nothing in the loop ever
   drives it), DS / RC / IS per group;
2. ``R`` online rounds (:func:`server.rounds.run_rounds`, the code behind ``hilobc rounds``)
   with the experienced simulated supervisor, starting from pi_0: ``--seed-db`` copies a
   database holding D_Init and its active pi_0 (the shipped pi_0's ``data/init.db``), so D_EH
   has the expert's frames; otherwise ``--init-model`` (the shipped ``pi0`` by default) is
   registered in an empty database, and D_EH then holds deployment frames only;
3. the base + pi_opt (the active model after the rounds) through eq. 4 on the evaluation
   suite, no supervisor;
4. the learning curve: per round the deployment intervention rate, the validation DS of the
   candidate and of pi_opt, the validation DA and whether the candidate was promoted;
5. **P_to before takeovers**: the round-1 candidate's P_to, recomputed offline on the
   deployment frames recorded *after* it was trained (round 2's), in the second before each
   takeover vs on ordinary frames without intervention vs on the intervention frames.

Target (issue "loop"): on long routes, with IS not lower, DS(base + MOBC) >= the lower of
1.3 x DS(base) and DS(base) + half the way to the supervised ceiling (the DS the same base
reaches with the experienced supervisor at test time, ``results/eval_<agent>_experienced_full.json``).

Prints a table and writes JSON (``results/loop_gain.json``).

    python bench/loop_gain.py [--agents weak,medium,strong] [--rounds 2] [--scale smoke]
                              [--init-model pi0] [--suite full] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _eval(agent: str, ids: list[str], workers: int, policy=None) -> dict:  # noqa: ANN001
    from sim.hil.evaluate import evaluate

    out = evaluate(ids, agent, seed=0, workers=workers, policy=policy)
    return {"groups": out["groups"], "routes": out["routes"]}


def p_to_before_takeovers(url: str, candidate: int, episodes: list[int]) -> dict:
    """Mean P_to of model ``candidate`` on frames of ``episodes``: the second (15 frames)
    before each takeover, ordinary frames without intervention, and intervention frames."""
    import torch
    from sqlalchemy import select
    from torch.utils.data import DataLoader

    from storage import registry
    from storage.datasets import PRE_TAKEOVER_FRAMES, FrameWindowDataset, SampleRef
    from storage.models import Frame
    from storage.schema import open_database
    from trainer.checkpoint import load_checkpoint

    engine = open_database(url, create=False)
    rec = registry.get(engine, candidate)
    model, _ = load_checkpoint(rec.checkpoint_path, expected_sha256=rec.sha256)
    with engine.connect() as c:
        rows = c.execute(
            select(Frame.id, Frame.episode_id, Frame.index, Frame.intervention)
            .where(Frame.episode_id.in_(episodes))
            .order_by(Frame.episode_id, Frame.index)
        ).all()
    by_ep: dict[int, dict[int, str]] = {}
    for _, ep, ix, kind in rows:
        by_ep.setdefault(ep, {})[ix] = kind
    pre: set[tuple[int, int]] = set()
    for ep, idx in by_ep.items():
        for ix, kind in idx.items():
            if kind != "none" and idx.get(ix - 1, "none") == "none":
                pre |= {
                    (ep, k) for k in range(ix - PRE_TAKEOVER_FRAMES, ix) if idx.get(k) == "none"
                }
    refs = [SampleRef(fid, ep, ix) for fid, ep, ix, _ in rows]
    kinds = [
        "pre" if (ep, ix) in pre else ("intervention" if kind != "none" else "other")
        for _, ep, ix, kind in rows
    ]
    ds = FrameWindowDataset(url, refs, model.cfg.window, image_hw=model.cfg.image_hw)
    ps: list[float] = []
    with torch.inference_mode():
        for b in DataLoader(ds, batch_size=32):
            out = model.predict(b["images"], b["motion"], b["targets"])
            ps += torch.sigmoid(out["to_logit"]).tolist()
    res: dict[str, dict] = {}
    for k in ("pre", "other", "intervention"):
        sel = [p for p, kk in zip(ps, kinds, strict=True) if kk == k]
        res[k] = {
            "frames": len(sel),
            "p_to_mean": round(sum(sel) / len(sel), 4) if sel else None,
            "share_over_0.5": round(sum(p > 0.5 for p in sel) / len(sel), 4) if sel else None,
        }
    return res


def _ceiling(agent: str, ids: list[str], workers: int) -> float | None:
    """Long-route DS of the base with the experienced supervisor at test time (measured here,
    and saved, when ``results/eval_<agent>_experienced_full.json`` is missing)."""
    p = ROOT / "results" / f"eval_{agent}_experienced_full.json"
    if not p.exists():
        from sim.hil.evaluate import evaluate, resolve_suite

        full = resolve_suite("full", 0)
        if sorted(ids) != sorted(full):
            return None  # a reduced evaluation suite: no ceiling of its own
        print(
            f"[{agent}] supervised ceiling (experienced) on the evaluation suite", file=sys.stderr
        )
        out = evaluate(full, agent, seed=0, workers=workers, supervisor="experienced")
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out))
    return float(json.loads(p.read_text())["groups"]["long"]["ds"])


def run_agent(agent: str, args: argparse.Namespace, ids: list[str]) -> dict:
    from server.rounds import RoundsConfig, run_rounds
    from storage import registry
    from storage.models import Episode, TrainingRound
    from storage.schema import open_database

    db = Path(args.dir) / f"{agent}.db"
    if db.exists() and not args.resume:
        db.unlink()
    if args.seed_db and not db.exists():
        # Start from a database that holds D_Init (and its pi_0): D_EH = D_Init U D_IA U D_Dep
        # needs the expert's frames, or the action heads learn from interventions alone.
        import shutil

        shutil.copyfile(args.seed_db, db)
    url = f"sqlite:///{db}"
    if db.exists():
        from storage.engine import make_engine
        from storage.migrate import upgrade

        upgrade(make_engine(url))  # a seed database may predate the newest migrations
    t0 = time.perf_counter()
    print(f"[{agent}] base alone on {len(ids)} evaluation routes", file=sys.stderr)
    base = _eval(agent, ids, args.workers)
    cfg = RoundsConfig(
        url=url, agent=agent, supervisor="experienced", rounds=args.rounds, scale=args.scale,
        workers=args.workers, init_model=args.init_model or None, out_dir=str(Path(args.dir) / f"{agent}-models"),
        mode=args.mode,
    )  # fmt: skip
    run_rounds(cfg)
    engine = open_database(url, create=False)
    from server.rounds import finished_rounds

    curve = finished_rounds(engine, cfg.key)
    opt = registry.active(engine)
    assert opt is not None
    print(f"[{agent}] base + MOBC v{opt.id} on the evaluation routes", file=sys.stderr)
    pol = ("mobc", {"path": opt.checkpoint_path, "sha256": opt.sha256, "version": opt.id})
    with_mobc = _eval(agent, ids, args.workers, pol)
    anticipation = None
    if len(curve) >= 2:
        from sqlalchemy import select

        with engine.connect() as c:
            created = c.execute(
                select(TrainingRound.created_at).where(TrainingRound.id == curve[1]["id"])
            ).scalar_one()
            r1_end = c.execute(
                select(TrainingRound.finished_at).where(TrainingRound.id == curve[0]["id"])
            ).scalar_one()
            eps = [
                e
                for (e,) in c.execute(
                    select(Episode.id).where(
                        Episode.supervisor.is_not(None),
                        Episode.started_at > r1_end,
                        Episode.started_at < created,
                    )
                ).all()
            ]
        if eps:
            anticipation = p_to_before_takeovers(url, curve[0]["candidate"], eps)
            anticipation["episodes"] = len(eps)
            anticipation["model"] = curve[0]["candidate"]
    g0 = (
        "long" if "long" in base["groups"] else next(iter(base["groups"]))
    )  # long on the full suite
    b, m = base["groups"][g0], with_mobc["groups"][g0]
    ceil = _ceiling(agent, ids, args.workers)
    target = 1.3 * b["ds"] if ceil is None else min(1.3 * b["ds"], b["ds"] + 0.5 * (ceil - b["ds"]))
    frames = {
        k: v
        for k, v in zip(
            ("d_init", "deployment", "intervention"),
            _frame_counts(engine),
            strict=True,
        )
    }
    return {
        "agent": agent,
        "rounds": args.rounds,
        "scale": args.scale,
        "mode": args.mode,
        "pi_opt": opt.id,
        "base": base["groups"],
        "base_mobc": with_mobc["groups"],
        "supervised_ceiling_long": ceil,
        "target_group": g0,
        "target_long_ds": round(target, 2),
        "target_met": m["ds"] >= target and m["is"] >= b["is"],
        "curve": curve,
        "p_to_before_takeovers": anticipation,
        "frames": frames,
        "wall_s": round(time.perf_counter() - t0, 1),
        "routes": {"base": base["routes"], "base_mobc": with_mobc["routes"]},
    }


def _frame_counts(engine) -> tuple[int, int, int]:  # noqa: ANN001
    from sqlalchemy import func, select

    from storage.models import Episode, Frame

    with engine.connect() as c:
        d_init = c.execute(
            select(func.count()).select_from(Frame).join(Episode).where(Episode.agent == "expert")
        ).scalar_one()
        dep = c.execute(
            select(func.count())
            .select_from(Frame)
            .join(Episode)
            .where(Episode.supervisor.is_not(None))
        ).scalar_one()
        iv = c.execute(
            select(func.count()).select_from(Frame).where(Frame.intervention != "none")
        ).scalar_one()
    return int(d_init), int(dep), int(iv)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", default="weak,medium,strong")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--scale", default="smoke", choices=["smoke", "full", "ci"])
    ap.add_argument(
        "--init-model", default="pi0", help="pi_0 of every database (path or shipped name)"
    )
    ap.add_argument("--suite", default="full", help="evaluation suite (seed 0)")
    ap.add_argument(
        "--seed-db", default=None,
        help="SQLite database each agent's loop starts from (its D_Init and active pi_0), copied",
    )  # fmt: skip
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--mode", default="finetune", choices=["finetune", "full", "bayes"],
                    help="how each round updates pi_opt (hilobc rounds --mode)")  # fmt: skip
    ap.add_argument("--dir", default=str(ROOT / "results" / "loop"), help="databases and models")
    ap.add_argument("--resume", action="store_true", help="keep existing databases (resume rounds)")
    ap.add_argument("--out", default=str(ROOT / "results" / "loop_gain.json"))
    args = ap.parse_args()
    import torch

    from sim.hil.evaluate import resolve_suite

    torch.set_num_threads(2)
    Path(args.dir).mkdir(parents=True, exist_ok=True)
    ids = resolve_suite(args.suite, 0)
    out_path = Path(args.out)
    done = json.loads(out_path.read_text()) if out_path.exists() else {}
    results = done.get("agents", {})
    for agent in [a.strip() for a in args.agents.split(",") if a.strip()]:
        results[agent] = run_agent(agent, args, ids)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(json.dumps({"suite": args.suite, "agents": results}, indent=1))
    _table(results)
    print(f"wrote {out_path}")


def _table(results: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="base vs base + MOBC (eq. 4) on the evaluation suite, after the online rounds")
    for c in (
        "agent",
        "rounds",
        "group",
        "DS base",
        "DS +MOBC",
        "IS base",
        "IS +MOBC",
        "target (long)",
        "met",
    ):
        t.add_column(c)
    for a, r in results.items():
        for g in r["base"]:
            b, m = r["base"][g], r["base_mobc"][g]
            long_ = g == r.get("target_group", "long")
            t.add_row(
                a, str(r["rounds"]), g, f"{b['ds']:.1f}", f"{m['ds']:.1f}", f"{b['is']:.3f}",
                f"{m['is']:.3f}", f"{r['target_long_ds']:.1f}" if long_ else "",
                ("yes" if r["target_met"] else "no") if long_ else "",
            )  # fmt: skip
    Console().print(t)
    c = Table(title="learning curve (per round)")
    for col in (
        "agent",
        "round",
        "trigger",
        "deploy iv rate",
        "val DS cand",
        "val DS pi_opt",
        "val DA",
        "promoted",
    ):
        c.add_column(col)
    for a, r in results.items():
        for s in r["curve"]:
            rate = s["deployments"][-1]["intervention_rate"] if s.get("deployments") else None
            da = s.get("val_da")
            c.add_row(
                a, str(s["round"]), s["trigger"], "" if rate is None else f"{100 * rate:.1f} %",
                f"{s['val_ds']:.1f}", f"{s['val_ds_opt']:.1f}", "n/a" if da is None else f"{da:.1f} %",
                "yes" if s["promoted"] else "no",
            )  # fmt: skip
    Console().print(c)
    for a, r in results.items():
        p = r.get("p_to_before_takeovers")
        if p:
            print(
                f"{a}: round-1 candidate's P_to on {p['episodes']} later deployment episodes: "
                f"1 s before takeovers {p['pre']['p_to_mean']} ({p['pre']['frames']} frames), "
                f"ordinary frames {p['other']['p_to_mean']} ({p['other']['frames']}), "
                f"interventions {p['intervention']['p_to_mean']} ({p['intervention']['frames']})"
            )


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
