"""``hilobc pretrain | train | rounds | models``: training MOBC from the database, the online
rounds (Algorithm 1) headless, and the model registry."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os

from hilobc.common import (
    CliError,
    Command,
    agent_arg,
    agent_spec,
    arch_args,
    console,
    db_arg,
    fail,
    fusion_of,
    nonempty,
    nonneg_int,
    open_db,
    positive_int,
    worker_count,
    workers_arg,
)
from sim.hil.supervisors import PROFILES


def _bayes_overrides(args: argparse.Namespace) -> dict:
    """``trainer.bayes.BayesConfig`` overrides from --prior-scale (checked there)."""
    s = getattr(args, "prior_scale", None)
    if s is not None and getattr(args, "mode", "finetune") != "bayes":
        raise ValueError("--prior-scale is for --mode bayes")
    if s is None:
        return {}
    from trainer.bayes import BayesConfig

    BayesConfig(prior_scale=s)  # its checks, before anything is opened
    return {"prior_scale": s}


def cmd_train(args: argparse.Namespace) -> int:
    if not args.distributed:
        return _train(args)
    from trainer import distributed

    try:
        ddp = distributed.init_from_env(args.cmd)
    except RuntimeError as e:
        return fail(str(e))
    try:
        if ddp.main:
            return _train(args)
        # The other ranks print nothing: rank 0 reports the round.
        with contextlib.redirect_stdout(io.StringIO()):
            return _train(args)
    finally:
        distributed.shutdown()


def _train(args: argparse.Namespace) -> int:
    from trainer.distributed import context
    from workflow.training import TrainingError, ensure_d_init, run_training

    role = "pi0" if args.cmd == "pretrain" else "candidate"
    import torch

    torch.set_num_threads(args.threads)  # the command's choice, not the library's
    try:
        model = _model_config(args)  # checked before anything is opened or collected
        bayes = _bayes_overrides(args)
        opts = {}
        if role != "pi0":
            opts = {k: getattr(args, k) for k in ("lr", "gamma_to", "iv_weight",
                                                  "calibration_folds")
                    if getattr(args, k) is not None}  # fmt: skip
            if args.freeze_trunk:
                opts["freeze_trunk"] = True
            from trainer.train import TrainConfig

            TrainConfig(**opts)  # refused here, before the database is read
        if args.micro_batches != 1:
            from trainer.train import TrainConfig

            opts["micro_batches"] = args.micro_batches
            TrainConfig(**opts)
        # pretrain may start from an empty database (it collects D_Init); train needs data.
        engine = open_db(args.db, create=role == "pi0")
    except (CliError, ValueError) as e:
        return fail(str(e))
    if role == "pi0" and context().main:
        ensure_d_init(engine, args.db, worker_count(2, 6, "routes"))
    context().barrier()  # with --distributed, every rank starts on the collected D_Init
    engine.dispose()
    try:
        out = run_training(
            args.db,
            scale=args.scale,
            model=model,
            deployment=not getattr(args, "no_deployment_negatives", False),
            init=getattr(args, "init", "none"),
            out_dir=args.out,
            role=role,
            epochs=args.epochs,
            max_samples=args.max_samples,
            max_frames=args.max_frames,
            workers=args.workers,
            mode=getattr(args, "mode", "finetune"),
            bayes=bayes,
            options=opts,
            progress=context().main,
        )
    except (TrainingError, ValueError) as e:
        return fail(str(e))
    if not context().main:
        return 0
    if out.get("bayes"):
        b = out["bayes"]
        print(f"bayes: {b['adapted_params']:,} adapted weights, posterior sigma mean "
              f"{b['sigma_mean']:.4f} (prior {b['prior_scale']}), relative change "
              f"{b['relative_change']:.4f}; latent expert recon MAE {b['cvae']['recon_mae']:.3f}, "
              f"KL {b['cvae']['kl']:.2f}")  # fmt: skip
    last = out["history"][-1]
    da = "n/a (no intervention frames)" if last["val_da"] is None else f"{last['val_da']:.1f} %"
    unscored = {
        k: v for k, v in out["dataset"].get("episode_status", {}).items() if k != "finished"
    }
    if unscored:
        print(
            "note: trained on the committed frames of "
            + ", ".join(f"{n} {k}" for k, n in sorted(unscored.items()))
            + " episodes too (valid corrective pairs; never scored drives)"
        )
    print(
        f"round {out['round']}: model version {out['model_version']} ({'pi_0, active' if role == 'pi0' else 'candidate'}) "
        f"-> {out['checkpoint']}"
    )
    print(
        f"  last epoch: loss {last['loss']:.3f}  L_act {last['l_act']:.3f}  L_brk {last['l_brk']:.3f}  "
        f"L_to {last['l_to']:.3f}  val DA {da}  val action error {last['val_action_error']:.3f}"
    )
    p = out.get("p_to")
    if p:
        print(f"  P_to on {p['frames']} held-out deployment frames ({p['positives']} takeover): "
              f"AUROC {p['auroc']} (parent {p.get('parent_auroc')}), ECE {p['ece']} "
              f"(uncalibrated {p['ece_raw']}), mean on ordinary frames {p['p_to_ordinary']}")  # fmt: skip
        if c := p.get("crossfit"):
            print(f"  calibrated on {c['frames']} frames of {c['episodes']} training episodes, "
                  f"out of {c['folds']} folds: AUROC {c['auroc']}")  # fmt: skip
    return 0


ARCH_OPTIONS = ("backbone", "motion_inputs", "view_pool", "window", "route_targets",
                "no_state_encoder", "no_transformer")  # fmt: skip


def _model_config(args: argparse.Namespace):
    """The MOBC architecture the options ask for, or None when none was given (the default,
    or the warm-start parent's)."""
    from trainer.model import MobcConfig

    given = {k: getattr(args, k) for k in ARCH_OPTIONS if getattr(args, k, None) is not None}
    return MobcConfig(**given) if given else None


def _train_options(args: argparse.Namespace) -> dict:
    """``TrainConfig`` fields given on the command line (``hilobc rounds``)."""
    out = {k: getattr(args, k) for k in ("lr", "epochs", "gamma_to", "iv_weight",
                                         "calibration_folds")
           if getattr(args, k) is not None}  # fmt: skip
    if args.freeze_trunk:
        out["freeze_trunk"] = True
    return out


def _rounds_fusion(args: argparse.Namespace) -> dict | None:
    f = fusion_of(args, ("mobc", {}))
    return None if f is None else f.to_json()


def cmd_rounds(args: argparse.Namespace) -> int:
    import torch

    from workflow.rounds import RoundsConfig, run_rounds
    from workflow.training import TrainingError

    torch.set_num_threads(args.threads)  # the command's choice, not the library's
    try:
        cfg = RoundsConfig(
            url=args.db, agent=args.agent, supervisor=args.supervisor, rounds=args.rounds,
            scale=args.scale, budget=args.budget, capacity=args.capacity, margin=args.margin,
            workers=worker_count(args.workers, 64, "routes"), init_model=args.init_model,
            model=_model_config(args), out_dir=args.out, mode=args.mode,
            se_factor=args.se_factor, is_tolerance=args.is_tolerance,
            train_options=_train_options(args), fusion=_rounds_fusion(args),
        )  # fmt: skip
        if args.init_model:
            agent_spec(argparse.Namespace(agent="learned", model=args.init_model, db=None))
        open_db(args.db).dispose()
    except (ValueError, CliError) as e:
        return fail(str(e))
    try:
        rows = run_rounds(cfg)
    except (TrainingError, ValueError, KeyError) as e:
        return fail(str(e.args[0]) if isinstance(e, KeyError) else str(e), 1)
    if args.json:
        print(json.dumps(rows))
        return 0
    if not rows:
        print(f"nothing to do: {args.rounds} round(s) of this loop are already finished")
    for r in rows:
        da = "n/a" if r["val_da"] is None else f"{r['val_da']:.1f} %"
        dep = r["deployments"][-1]
        print(
            f"round {r['round']}: trigger {r['trigger']}, {r['new_intervention_frames']} new "
            f"intervention frames (rate {100 * dep['intervention_rate']:.1f} %), "
            f"{r['samples']} samples, loss {r['loss']:.3f}, val DA {da}; "
            f"val DS {r['val_ds']:.1f} vs pi_opt {r['val_ds_opt']:.1f} -> "
            f"{'promoted v' + str(r['candidate']) if r['promoted'] else 'kept v' + str(r['parent'])}"
        )
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    from storage import registry

    try:
        engine = open_db(args.db, create=args.action == "register")
    except CliError as e:
        return fail(str(e))
    try:
        if args.action == "register":
            from workflow.models import ModelSpecError, register_model

            if args.id is None:
                return fail("models register needs a checkpoint path or a shipped model's name")
            try:
                got = register_model(engine, args.id, args.db)
            except ModelSpecError as e:
                return fail(str(e))
            r = got.record
            what = "registered" if got.new else "already registered"
            print(f"{args.id}: {what} as model version {r.id} ({r.status}, role {r.role})")
            return 0
        if args.action == "activate":
            if args.id is None:
                return fail("models activate needs a version id: hilobc models activate ID")
            try:
                vid = positive_int(args.id)
            except argparse.ArgumentTypeError as e:
                return fail(f"models activate: {e}")
            rec = registry.promote(engine, vid, reason="activate", force=args.force)
            print(f"model version {rec.id} is active ({rec.checkpoint_path})")
            return 0
        if args.action == "rollback":
            rec = registry.rollback(engine)
            print(f"rolled back: model version {rec.id} is active again ({rec.checkpoint_path})")
            return 0
    except registry.RegistryError as e:
        return fail(str(e))
    rows = registry.list_versions(engine)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "id": r.id, "status": r.status, "role": r.role, "parent": r.parent_id,
                        "checkpoint": r.checkpoint_path, "sha256": r.sha256,
                        "created_at": r.created_at.isoformat(), "metrics": r.metrics,
                    }
                    for r in rows
                ]
            )
        )  # fmt: skip
        return 0
    if not rows:
        print("no model versions yet: hilobc pretrain --db URL trains pi_0")
        return 0
    from rich.table import Table

    t = Table(title=f"model versions in {args.db}")
    for col in (
        "id",
        "status",
        "role",
        "parent",
        "best val DA",
        "last loss",
        "val DS (loop)",
        "created",
        "checkpoint",
    ):
        t.add_column(col)
    for r in rows:
        da = r.metrics.get("best_val_da")
        loss = (r.metrics.get("final") or {}).get("loss")
        # Validation DS per loop (workflow/rounds.py keys them 'val:<agent>:<scale>').
        vds = ", ".join(
            f"{k.split(':')[1]} {v['ds']:.1f}"
            for k, v in sorted(r.metrics.items())
            if k.startswith("val:") and isinstance(v, dict) and "ds" in v
        )
        t.add_row(
            str(r.id), r.status, r.role, "" if r.parent_id is None else str(r.parent_id),
            "n/a" if da is None else f"{da:.1f} %", "" if loss is None else f"{loss:.3f}", vds,
            r.created_at.strftime("%Y-%m-%d %H:%M"), r.checkpoint_path,
        )  # fmt: skip
    console().print(t)
    return 0


def add_commands(cmd: Command) -> None:
    """Register this group's commands (``cmd`` makes a subcommand parser)."""
    for name, helptext, example in (
        (
            "train", "one MOBC training round on D_EH; registers a candidate",
            "hilobc train --db data/hilobc.db --scale smoke --epochs 2",
        ),
        (
            "pretrain", "train pi_0 on D_Init (collects it first if missing)",
            "hilobc pretrain --db data/hilobc.db --scale smoke",
        ),
    ):  # fmt: skip
        tr = cmd(name, helptext, example)
        db_arg(tr)
        tr.add_argument(
            "--scale", choices=["smoke", "paper"], default="smoke",
            help="smoke = a few epochs on a capped sample count (minutes on a CPU); "
            "paper = the paper's schedule",
        )  # fmt: skip
        if name == "train":
            tr.add_argument(
                "--init",
                default="auto",
                type=nonempty("--init"),
                metavar="SPEC",
                help="warm-start from: auto (the active model when there is one), active, none "
                "(from scratch), or any model: a .safetensors path, a shipped name (pi0) or a "
                "version id; a file is registered first (into an empty registry as pi_0)",
            )
            tr.add_argument(
                "--mode", choices=["finetune", "full", "bayes"], default="finetune",
                help="finetune: gradient descent from --init; full: from scratch; bayes: the "
                "SGVB posterior update of the active model's last layers (a posterior and a "
                "per-frame uncertainty)",
            )  # fmt: skip
            tr.add_argument(
                "--prior-scale", type=float, default=None, metavar="S",
                help="bayes: the prior's standard deviation around the active model's weights "
                "(default 0.02; wider lets the data shape the posterior spread more)",
            )  # fmt: skip
        tr.add_argument("--out", default="data/models", help="checkpoint directory")
        arch_args(tr)
        if name == "train":
            tr.add_argument(
                "--no-deployment-negatives", action="store_true",
                help="leave supervised frames without intervention out of D_EH (ablation)",
            )  # fmt: skip
            tr.add_argument("--freeze-trunk", action="store_true",
                            help="finetune the last layer and heads on cached trunk tokens")  # fmt: skip
            tr.add_argument("--calibration-folds", type=int, default=None, metavar="K",
                            help="with --freeze-trunk: calibrate P_to on out-of-fold logits of K folds of the training episodes, not on half of the held-out ones (2-10; default: the held-out half)")  # fmt: skip
            tr.add_argument("--lr", type=float, default=None, help="learning rate")
            tr.add_argument("--gamma-to", type=float, default=None, help="focal gamma of L_to")
            tr.add_argument("--iv-weight", type=float, default=None,
                            help="weight of intervention frames in the action loss")  # fmt: skip
        tr.add_argument(
            "--epochs", type=positive_int, default=None, help="override the scale's epochs"
        )
        tr.add_argument(
            "--max-samples", type=positive_int, default=None, help="cap training samples per epoch"
        )
        tr.add_argument(
            "--max-frames",
            type=positive_int,
            default=None,
            help="train on the oldest episodes holding at most this many frames",
        )
        tr.add_argument("--workers", type=nonneg_int, default=0, help="DataLoader worker processes")
        tr.add_argument(
            "--threads", type=positive_int, default=max(1, min(os.cpu_count() or 1, 8)),
            help="torch threads for training (per rank with --distributed)",
        )  # fmt: skip
        tr.add_argument(
            "--micro-batches", type=positive_int, default=1, metavar="M",
            help="accumulate gradients over M micro-batches per step (less memory; with M = N "
            "one process takes the steps of N --distributed ranks)",
        )  # fmt: skip
        tr.add_argument(
            "--distributed", action="store_true",
            help="train with DDP under torchrun (torchrun --nproc-per-node N -m hilobc "
            f"{name} --distributed ...): gloo on the CPU, NCCL on GPUs; rank 0 writes and "
            "registers the checkpoint",
        )  # fmt: skip
        tr.set_defaults(func=cmd_train)

    ro = cmd(
        "rounds", "online rounds (Algorithm 1): deploy with a supervisor, train, validate, promote",
        "hilobc rounds --agent weak --supervisor experienced --rounds 2 --scale smoke --db data/loop.db",
    )  # fmt: skip
    agent_arg(ro, required=True)
    ro.add_argument("--supervisor", required=True, type=nonempty("--supervisor"),
                    help=f"simulated supervisor profile ({', '.join(PROFILES)})")  # fmt: skip
    ro.add_argument("--rounds", type=positive_int, required=True, help="rounds to have finished")
    db_arg(ro)
    ro.add_argument("--scale", choices=["smoke", "full", "ci"], default="smoke",
                    help="smoke: 6 deployment routes (seed 3) and the 16 validation routes (seed "
                    "4, 4 of them long), about 20 min per round; full: all 64 deployment "
                    "routes and the same 16; ci: 2 and 2 tiny routes (tests)")  # fmt: skip
    ro.add_argument("--budget", type=nonneg_int, default=None,
                    help="cap on intervention frames per deployment (whole collection)")  # fmt: skip
    ro.add_argument("--capacity", type=positive_int, default=None,
                    help="capacity trigger: new intervention frames per round (scale default)")  # fmt: skip
    ro.add_argument("--margin", type=float, default=1.0,
                    help="validation DS points a candidate must gain to be promoted")  # fmt: skip
    ro.add_argument("--init-model", default=None,
                    help="with an empty registry: register this checkpoint (path or shipped "
                    "name, e.g. pi0) as pi_0 instead of pretraining one")  # fmt: skip
    ro.add_argument("--out", default="data/models", help="checkpoint directory")
    ro.add_argument("--mode", choices=["finetune", "full", "bayes"], default="finetune",
                    help="how each round updates pi_opt (see hilobc train --mode)")  # fmt: skip
    workers_arg(ro)
    ro.add_argument(
        "--threads", type=positive_int, default=max(1, min(os.cpu_count() or 1, 8)),
        help="torch threads for training",
    )  # fmt: skip
    ro.add_argument("--json", action="store_true", help="print the rounds as JSON")
    g = ro.add_argument_group("learning (issue 'learn'; defaults: the paper's)")
    g.add_argument("--freeze-trunk", action="store_true",
                   help="finetune the last layer and heads on cached trunk tokens")  # fmt: skip
    g.add_argument("--calibration-folds", type=int, default=None, metavar="K",
                   help="with --freeze-trunk: calibrate P_to on out-of-fold logits of K folds of the training episodes, not on half of the held-out ones (2-10; default: the held-out half)")  # fmt: skip
    g.add_argument("--lr", type=float, default=None, help="learning rate of a round")
    g.add_argument("--epochs", type=positive_int, default=None, help="epochs of a round")
    g.add_argument("--gamma-to", type=float, default=None, help="focal gamma of P_to's loss")
    g.add_argument("--iv-weight", type=float, default=None,
                   help="weight of intervention frames in the action loss")  # fmt: skip
    g.add_argument("--se-factor", type=float, default=2.0,
                   help="promote when the mean paired dDS exceeds this many standard errors")  # fmt: skip
    g.add_argument("--is-tolerance", type=float, default=0.01,
                   help="... and the mean IS falls at most this much")  # fmt: skip
    from sim.hil.fusion import FUSIONS

    g.add_argument("--fusion", choices=FUSIONS, default=None,
                   help="arbitration candidates are validated and served with (default blend)")  # fmt: skip
    g.add_argument("--tau-on", type=float, default=None, help="gate: take over above (0.5)")
    g.add_argument("--tau-off", type=float, default=None, help="gate: hand back below (0.3)")
    g.add_argument("--dwell-s", type=float, default=None, help="gate: hold at least [s] (1)")
    g.add_argument("--tau-share", type=float, default=None, metavar="S",
                   help="gate: each candidate raises tau_on until at most S of its held-out "
                   "ordinary frames pass it")  # fmt: skip
    g.add_argument("--agree-steer", type=float, default=None, metavar="D",
                   help="gate: hand back only when the base steers within D of MOBC")  # fmt: skip
    g.add_argument("--max-hold-s", type=float, default=None, metavar="S",
                   help="gate with --agree-steer: hand back anyway after S s (5)")  # fmt: skip
    g.add_argument("--side-yield", type=float, default=None, metavar="D",
                   help="the base steers while a perceived car is beside the ego on the side "
                   "MOBC would steer toward by more than D")  # fmt: skip
    g.add_argument("--brake-safe", action="store_true",
                   help="the larger brake wins (with --steer-only: MOBC's brake counts while "
                   "it steers)")  # fmt: skip
    g.add_argument("--steer-only", action="store_true", help="MOBC steers, the base pedals")
    arch_args(ro)
    ro.set_defaults(func=cmd_rounds)

    mo = cmd(
        "models", "list model versions; activate one; roll back to the previous one; register a checkpoint",
        "hilobc models --db data/hilobc.db   |   hilobc models activate 3   |   hilobc models rollback"
        "   |   hilobc models register pi0",
    )  # fmt: skip
    mo.add_argument("action", nargs="?", choices=["list", "activate", "rollback", "register"],
                    default="list")  # fmt: skip
    mo.add_argument("id", nargs="?", default=None, metavar="ID|SPEC",
                    help="activate: a version id; register: a .safetensors path or a shipped "
                    "model's name (pi0, weak-opt, ...), verified and registered once (into an "
                    "empty registry as the active pi_0, otherwise as a candidate)")  # fmt: skip
    mo.add_argument("--force", action="store_true",
                    help="activate a rejected version anyway (validation refused it)")  # fmt: skip
    db_arg(mo)
    mo.add_argument("--json", action="store_true", help="print JSON instead of a table")
    mo.set_defaults(func=cmd_models)
