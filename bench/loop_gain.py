"""Does the loop lift each base agent? Base alone vs base + MOBC after R online rounds.

For each base agent (weak, medium, strong by default), in its own database:

1. on the evaluation suite (the fixed seed-0 suite; nothing in the loop ever drives it): the
   base alone, and the base with the experienced simulated supervisor (the ceiling, measured
   on every run since it moves with the supervisor), DS / RC / IS and infractions by type;
2. ``R`` online rounds (:func:`workflow.rounds.run_rounds`, the code behind ``hilobc rounds``)
   with the experienced supervisor, starting from pi_0: ``--seed-db`` copies a database holding
   D_Init and its active pi_0; otherwise ``--init-model`` (the shipped ``pi0`` by default) is
   registered in an empty database, and D_EH then holds deployment frames only. The rounds'
   options (``--freeze-trunk``, ``--lr``, ``--epochs``, ``--fusion`` ...) are those of
   ``hilobc rounds``;
3. the base + pi_0 and the base + pi_opt (the active model after the rounds), with the loop's
   fusion, on the evaluation suite, no supervisor; the share of frames MOBC held control;
4. per round: the trigger, the deployment intervention rate, P_to on held-out deployment
   episodes (AUROC, ECE, mean on ordinary frames: ``trainer.calibration``), the validation DA,
   the paired validation dDS +- SE and dIS, and whether the candidate was promoted;
5. the learning efficiency: evaluation DS gained on the target group per minute of supervisor
   intervention in the loop's deployments.

Target (issue "learn"): on long routes, DS(base + pi_opt) >= the lower of 1.3 x DS(base) and
DS(base) + half the way to the supervised ceiling, with IS >= IS(base) - 0.02.

Prints tables (markdown), writes JSON (``results/loop_gain.json``) and the learning curves
(``docs/loop_gain.png``).

    python bench/loop_gain.py [--agents weak,medium,strong] [--rounds 2] [--scale smoke]
                              [--init-model pi0] [--suite full] [--workers 2]
                              [--freeze-trunk] [--fusion gate --tau-on 0.5 --tau-off 0.3]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _eval(agent: str, ids: list[str], workers: int, policy=None, fusion=None) -> dict:
    from sim.hil.evaluate import evaluate

    out = evaluate(ids, agent, seed=0, workers=workers, policy=policy, fusion=fusion)
    return {"groups": out["groups"], "routes": out["routes"]}


def _ceiling(agent: str, ids: list[str], workers: int, out_dir: Path, supervisor: str) -> dict:
    """The supervised ceiling: the base with the experienced supervisor at test time, on the
    evaluation routes (no learned policy, so no cameras: cheap). Measured on every run, since
    it moves with the simulated supervisor (``bench/supervisor_safety.py``)."""
    from sim.hil.evaluate import evaluate

    print(f"[{agent}] supervised ceiling ({supervisor}) on {len(ids)} routes", file=sys.stderr)
    out = evaluate(ids, agent, seed=0, workers=workers, supervisor=supervisor)
    (out_dir / f"ceiling_{agent}.json").write_text(json.dumps(out))
    return out["groups"]


def run_agent(agent: str, args: argparse.Namespace, ids: list[str]) -> dict:
    from storage import registry
    from storage.schema import open_database
    from workflow.round_queue import round_history
    from workflow.rounds import RoundsConfig, finished_rounds, run_rounds

    db = Path(args.dir) / f"{agent}.db"
    if db.exists() and not args.resume:
        db.unlink()
    if args.seed_db and not db.exists():
        # Start from a database that holds D_Init (and its pi_0): the action heads then also
        # learn from the expert's frames, not from interventions alone.
        import shutil

        shutil.copyfile(args.seed_db, db)
    url = f"sqlite:///{db}"
    if db.exists():
        from storage.engine import make_engine
        from storage.migrate import upgrade

        upgrade(make_engine(url))  # a seed database may predate the newest migrations
    t0 = time.perf_counter()
    fusion = _fusion(args)
    print(f"[{agent}] base alone on {len(ids)} evaluation routes", file=sys.stderr)
    base = _eval(agent, ids, args.workers)
    ceiling = _ceiling(agent, ids, args.workers, Path(args.dir), args.supervisor)
    train_options = {"freeze_trunk": args.freeze_trunk}
    if args.lr is not None:
        train_options["lr"] = args.lr
    if args.epochs is not None:
        train_options["epochs"] = args.epochs
    if args.calibration_folds:
        train_options["calibration_folds"] = args.calibration_folds
    cfg = RoundsConfig(
        url=url, agent=agent, supervisor=args.supervisor, rounds=args.rounds, scale=args.scale,
        workers=args.workers, init_model=args.init_model or None, capacity=args.capacity,
        out_dir=str(Path(args.dir) / f"{agent}-models"), mode=args.mode,
        train_options=train_options, fusion=fusion.to_json() if fusion else None,
    )  # fmt: skip
    t_loop = time.perf_counter()
    run_rounds(cfg)
    loop_s = time.perf_counter() - t_loop
    engine = open_database(url, create=False)
    curve = finished_rounds(engine, cfg.key)
    history = {h["id"]: h for h in round_history(engine, limit=1000)}
    summaries = _summaries(engine, [c["id"] for c in curve])
    opt = registry.active(engine)
    pi0 = next(r for r in registry.list_versions(engine) if r.parent_id is None)
    assert opt is not None
    rows = {"base": base, "ceiling": {"groups": ceiling}}
    for name, rec in (("pi0", pi0), ("pi_opt", opt)):
        if name == "pi0" and args.skip_pi0:
            rows["pi0"] = {"groups": {}, "skipped": True}
            continue
        if name == "pi_opt" and opt.id == pi0.id and not args.skip_pi0:
            rows["pi_opt"] = rows["pi0"]  # nothing was promoted: the same drive
            continue
        if name == "pi_opt" and opt.id == pi0.id and fusion is not None and fusion.mode == "gate":
            # Nothing was promoted, and under the gate pi_0 (P_to ~0.006, never above tau_on:
            # measured, README) never takes control: the drive is the base's, frame for frame.
            rows["pi_opt"] = {"groups": {g: v | {"mobc_share": 0.0} for g, v in
                                         base["groups"].items()},
                              "same_as": "base"}  # fmt: skip
            continue
        print(f"[{agent}] base + {name} (v{rec.id}) on the evaluation routes", file=sys.stderr)
        pol = ("mobc", {"path": rec.checkpoint_path, "sha256": rec.sha256, "version": rec.id})
        rows[name] = _eval(agent, ids, args.workers, pol, fusion)
    g0 = "long" if "long" in base["groups"] else next(iter(base["groups"]))
    b, m, c = base["groups"][g0], rows["pi_opt"]["groups"][g0], ceiling[g0]
    target = min(1.3 * b["ds"], b["ds"] + 0.5 * (c["ds"] - b["ds"]))
    frames = dict(zip(("d_init", "deployment", "intervention"), _frame_counts(engine),
                      strict=True))  # fmt: skip
    iv_min = frames["intervention"] / 15.0 / 60.0
    return {
        "agent": agent,
        "rounds": args.rounds,
        "scale": args.scale,
        "capacity": args.capacity,
        "mode": args.mode,
        "train_options": train_options,
        "fusion": fusion.to_json() if fusion else None,
        "pi0": pi0.id,
        "pi_opt": opt.id,
        "groups": {k: v["groups"] for k, v in rows.items()},
        "target_group": g0,
        "target_ds": round(target, 2),
        "target_met": m["ds"] >= target and m["is"] >= b["is"] - 0.02,
        "halfway_met": m["ds"] >= b["ds"] + 0.5 * (c["ds"] - b["ds"]),
        "curve": [
            c | {"summary": summaries.get(c["id"], {}), "history": history.get(c["id"], {})}
            for c in curve
        ],  # fmt: skip
        "frames": frames,
        "intervention_minutes": round(iv_min, 2),
        "ds_per_intervention_minute": round((m["ds"] - b["ds"]) / iv_min, 3) if iv_min else None,
        "loop_s": round(loop_s, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
        "routes": {k: v.get("routes") for k, v in rows.items() if "routes" in v},
    }


def _summaries(engine, ids: list[int]) -> dict[int, dict]:
    from sqlalchemy import select

    from storage.models import TrainingRound

    with engine.connect() as c:
        got = c.execute(
            select(TrainingRound.id, TrainingRound.metrics).where(TrainingRound.id.in_(ids))
        ).all()
    return {i: (m or {}).get("summary") or {} for i, m in got}


def _fusion(args: argparse.Namespace):
    from sim.hil.fusion import FusionConfig

    if args.fusion is None:
        mods = [f"--{k.replace('_', '-')}" for k in ("brake_safe", "steer_only", "side_yield",
                "agree_steer", "tau_share", "max_hold_s") if getattr(args, k) not in (None, False)]  # fmt: skip
        if mods:
            raise SystemExit(f"{' / '.join(mods)} modify an arbitration: add --fusion blend|gate")
        return None
    kw = {"mode": args.fusion, "brake_safe": args.brake_safe, "steer_only": args.steer_only,
          "side_yield": args.side_yield}  # fmt: skip
    if args.fusion == "gate":
        kw |= {"tau_on": args.tau_on, "tau_off": args.tau_off, "tau_share": args.tau_share,
               "agree_steer": args.agree_steer}  # fmt: skip
        if args.max_hold_s is not None:
            kw["max_hold_s"] = args.max_hold_s
    return FusionConfig(**kw)


def _frame_counts(engine) -> tuple[int, int, int]:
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
    ap.add_argument("--supervisor", default="experienced",
                    help="simulated supervisor of the rounds and the ceiling (sim.hil.supervisors."
                         "PROFILES; experienced-red-hold: session 30's experiment)")  # fmt: skip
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
    ap.add_argument("--capacity", type=int, default=None,
                    help="new intervention frames that start a round (hilobc rounds --capacity; "
                    "default: the scale's)")  # fmt: skip
    ap.add_argument("--mode", default="finetune", choices=["finetune", "full", "bayes"],
                    help="how each round updates pi_opt (hilobc rounds --mode)")  # fmt: skip
    ap.add_argument("--freeze-trunk", action="store_true", help="hilobc rounds --freeze-trunk")
    ap.add_argument("--calibration-folds", type=int, default=None, metavar="K",
                    help="hilobc rounds --calibration-folds")  # fmt: skip
    ap.add_argument("--lr", type=float, default=None, help="a round's learning rate")
    ap.add_argument("--epochs", type=int, default=None, help="a round's epochs")
    ap.add_argument("--fusion", choices=["blend", "gate"], default=None)
    ap.add_argument("--tau-on", type=float, default=0.5)
    ap.add_argument("--tau-off", type=float, default=0.3)
    ap.add_argument("--tau-share", type=float, default=None,
                    help="gate: each model's tau_on chosen on held-out frames (hilobc rounds "
                    "--tau-share); pi_opt is then evaluated with its own thresholds")  # fmt: skip
    ap.add_argument(
        "--agree-steer",
        type=float,
        default=None,
        help="gate: hand back only when the base steers within this of MOBC",
    )
    ap.add_argument(
        "--max-hold-s",
        type=float,
        default=None,
        help="gate with --agree-steer: hand back anyway after this [s]",
    )
    ap.add_argument(
        "--side-yield",
        type=float,
        default=None,
        help="the base steers while a perceived car is beside the ego on the side MOBC would "
        "steer toward by more than this (hilobc rounds --side-yield)",
    )
    ap.add_argument("--brake-safe", action="store_true")
    ap.add_argument("--steer-only", action="store_true")
    ap.add_argument("--png", default=str(ROOT / "docs" / "loop_gain.png"))
    ap.add_argument("--skip-pi0", action="store_true",
                    help="do not evaluate base + pi_0 (under the gate, pi_0's P_to of ~0.006 "
                    "never takes control: the drive is the base's)")  # fmt: skip
    ap.add_argument("--dir", default=str(ROOT / "results" / "loop"), help="databases and models")
    ap.add_argument("--resume", action="store_true", help="keep existing databases (resume rounds)")
    ap.add_argument("--out", default=str(ROOT / "results" / "loop_gain.json"))
    args = ap.parse_args()
    try:
        _fusion(args)  # refuse a bad arbitration before any database is touched
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if args.capacity is not None and args.capacity < 1:
        raise SystemExit("--capacity must be >= 1")
    from sim.hil.supervisors import PROFILES

    if args.supervisor not in PROFILES:
        raise SystemExit(f"unknown supervisor {args.supervisor!r}; known: {', '.join(PROFILES)}")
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
    _plot(results, Path(args.png))
    print(f"wrote {out_path} and {args.png}")


def _fmt(g: dict | None) -> str:
    if not g:
        return "-"
    inf = ", ".join(f"{k.replace('collision_', 'coll. ')} {v}" for k, v in g.get("infractions",
                    {}).items())  # fmt: skip
    return f"{g['ds']:.1f} / {g['rc']:.1f} / {g['is']:.3f}" + (f" ({inf})" if inf else "")


def _table(results: dict) -> None:
    print("\n| agent | group | base (DS / RC / IS, infractions) | + supervisor (ceiling) | "
          "+ pi_0 | + pi_opt | MOBC drives (pi_opt) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for a, r in results.items():
        gs = r["groups"]
        for g in gs["base"]:
            share = gs["pi_opt"].get(g, {}).get("mobc_share")
            print(f"| {a} | {g} | {_fmt(gs['base'].get(g))} | {_fmt(gs['ceiling'].get(g))} | "
                  f"{_fmt(gs['pi0'].get(g))} | {_fmt(gs['pi_opt'].get(g))} | "
                  f"{'-' if share is None else f'{100 * share:.1f} %'} |")  # fmt: skip
    print(
        "\n| agent | target (long DS) | met | halfway | DS per intervention minute | loop [min] |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for a, r in results.items():
        print(f"| {a} | {r['target_ds']:.1f} | {'yes' if r['target_met'] else 'no'} | "
              f"{'yes' if r['halfway_met'] else 'no'} | {r['ds_per_intervention_minute']} | "
              f"{r['loop_s'] / 60:.1f} |")  # fmt: skip
    print("\n| agent | round | trigger | deploy iv rate | P_to AUROC / ECE / ordinary | val DA | "
          "val dDS +- SE | dIS | promoted |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for a, r in results.items():
        for c in r["curve"]:
            s = c.get("summary") or {}
            dep = s.get("deployments") or []
            rate = dep[-1]["intervention_rate"] if dep else None
            p = s.get("p_to") or {}
            da = s.get("val_da")
            d, se = s.get("delta_ds"), s.get("delta_ds_se")
            print(f"| {a} | {s.get('round')} | {s.get('trigger')} | "
                  f"{'-' if rate is None else f'{100 * rate:.1f} %'} | "
                  f"{p.get('auroc')} / {p.get('ece')} / {p.get('p_to_ordinary')} | "
                  f"{'n/a' if da is None else f'{da:.1f} %'} | "
                  f"{'-' if d is None else f'{d:+.2f} +- {se:.2f}'} | {s.get('delta_is')} | "
                  f"{'yes' if s.get('promoted') else 'no'} |")  # fmt: skip


def _plot(results: dict, path: Path) -> None:
    """Learning curves: pi_opt's validation DS (and each round's candidate's, dashed) and the
    deployment intervention rate per round, one line per agent."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for a, r in results.items():
        xs, ds, cand, iv = [], [], [], []
        for c in r["curve"]:
            s = c.get("summary") or {}
            if not xs:
                xs.append(0)
                ds.append(s.get("val_ds_opt"))
            xs.append(s.get("round"))
            ds.append(s.get("val_ds") if s.get("promoted") else ds[-1])
            cand.append(s.get("val_ds"))
            dep = s.get("deployments") or []
            iv.append(100 * dep[-1]["intervention_rate"] if dep else None)
        (line,) = ax1.plot(xs, ds, marker="o", label=f"{a}: pi_opt")
        # Each round's candidate, promoted or not: a refused round leaves pi_opt flat.
        ax1.plot(xs[1:], cand, marker="x", linestyle="--", color=line.get_color(),
                 label=f"{a}: candidate")  # fmt: skip
        ax2.plot(xs[1:], iv, marker="o", label=a)
    ax1.set(xlabel="round", ylabel="validation DS [0-100]",
            title="pi_opt and each round's candidate on validation")  # fmt: skip
    ax2.set(xlabel="round", ylabel="intervention frames in deployment [%]",
            title="supervisor interventions")  # fmt: skip
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend()
        ax.xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
