"""The ``hilobc`` command line.

Commands: ``routes``, ``drive``, ``eval``, ``render``, ``db``, ``collect``, ``export``,
``train``, ``pretrain``, ``demo``. Commands parse, call a service, and print.

Exit codes: 0 success; 1 a job failed at run time (one clear line, e.g. a read-only database);
2 bad input (an unknown route, agent, checkpoint or argument); 130 / 143 stopped by SIGINT /
SIGTERM (episodes in progress are marked aborted, committed frames kept; sim/jobs.py);
141 the output pipe was closed (``| head``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
from pathlib import Path

EXIT_USAGE = 2
EXIT_RUNTIME = 1
MAX_SEED = 2**31 - 1
"""Seeds are stored in 32-bit integer columns (PostgreSQL ``integer``)."""


def _fail(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"hilobc: error: {msg}", file=sys.stderr)
    return code


def _console():  # noqa: ANN202
    """A rich console; into a pipe or file it does not cut lines to 80 columns."""
    from rich.console import Console

    return Console() if sys.stdout.isatty() else Console(width=1000, no_color=True)


def _seed(v: str) -> int:
    """An argparse type: a seed in 0..2^31-1."""
    try:
        n = int(v)
    except ValueError:
        n = -1
    if not 0 <= n <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected a seed in 0..{MAX_SEED}, got {v!r}")
    return n


def _nonempty(what: str):  # noqa: ANN202
    def parse(v: str) -> str:
        if not v.strip():
            raise argparse.ArgumentTypeError(f"{what} must not be empty")
        return v

    return parse


def _int_at_least(minimum: int, what: str):  # noqa: ANN202
    """An argparse type: an integer >= ``minimum``."""

    def parse(v: str) -> int:
        try:
            n = int(v)
        except ValueError:
            n = minimum - 1
        if n < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v!r}")
        return n

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_nonneg_int = _int_at_least(0, "a non-negative integer")


def cmd_agents(args: argparse.Namespace) -> int:
    from sim.agents.base import agent_entries, describe_agent

    rows = []
    for name, e in agent_entries().items():
        try:
            desc = describe_agent(name)
        except Exception as ex:  # noqa: BLE001  (a broken plugin is listed, with why)
            desc = f"(cannot be loaded: {type(ex).__name__}: {ex})"
        rows.append({"name": name, "source": e.source, "target": e.target, "description": desc})
    if args.json:
        print(json.dumps(rows))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table("agent", "from", "description")
    for r in rows:
        t.add_row(r["name"], r["source"], r["description"])
    Console().print(t)
    return 0


def cmd_routes(args: argparse.Namespace) -> int:
    from sim.road.routes import get_route, suite_ids

    rows = [get_route(rid).summary() for rid in suite_ids(args.seed)]
    if args.json:
        print(json.dumps(rows, indent=None))
        return 0
    from rich.table import Table

    t = Table(title=f"Route suite (seed {args.seed}): {len(rows)} routes")
    for col in (
        "id",
        "group",
        "scenarios",
        "length m",
        "limit s",
        "condition",
        "density",
        "instr.",
        "manoeuvres",
    ):
        t.add_column(col)
    for r in rows:
        t.add_row(
            r["id"],
            r["group"],
            ",".join(r["scenarios"]),
            f"{r['length_m']:.0f}",
            f"{r['time_limit_s']:.0f}",
            r["condition"],
            f"{r['density']:.1f}",
            str(r["instructions"]),
            str(r["manoeuvres"]),
        )
    _console().print(t)
    return 0


def _agent_spec(args: argparse.Namespace) -> tuple[str, dict, tuple[str, dict] | None]:
    """The agent name, its kwargs, and the learned policy that drives beside it (eq. 4).

    * ``--agent A --model M``: base agent A together with MOBC M through eq. 4;
    * ``--agent learned --model M`` (or ``--db URL`` alone: its active model): MOBC alone;
    * M is a checkpoint path, ``active`` or a version id (with ``--db``).

    The checkpoint is verified here, in the command's process (against the registry's sha256
    when it comes from ``--db``), so a bad one is one message and exit 2, never a traceback in
    a worker, and ``--model`` is never silently ignored."""
    from trainer.agent import resolve_model
    from trainer.checkpoint import CheckpointError, load_checkpoint

    spec = getattr(args, "model", None)
    db = getattr(args, "db", None)
    if spec is None and args.agent != "learned":
        return args.agent, {}, None
    if spec is None:
        spec = "active" if db else None
        if spec is None:
            raise _CliError(
                "the learned agent needs --model PATH or --db URL (whose active model it loads)"
            )
    try:
        ref = resolve_model(spec, db)
    except (*_db_errors(), KeyError) as e:
        raise _CliError(str(e.args[0]) if isinstance(e, KeyError) else str(e)) from None
    try:
        load_checkpoint(ref.path, expected_sha256=ref.sha256)
    except CheckpointError as e:
        raise _CliError(str(e)) from None
    kw = {"model": ref.path, "sha256": ref.sha256, "version": ref.version}
    if args.agent == "learned":
        return "learned", kw, None
    return (
        args.agent,
        {},
        ("mobc", {"path": ref.path, "sha256": ref.sha256, "version": ref.version}),
    )


def _model_json(
    kw: dict, policy: tuple[str, dict] | None, fusion: str | None = None
) -> dict | None:
    """What the JSON of drive/eval says about the model that drove (None without one);
    ``fusion`` is the arbitration that ran (``EpisodeResult.fusion``)."""
    src = policy[1] if policy else (kw if "model" in kw else None)
    if src is None:
        return None
    arb = "alone" if not policy else ("eq4" if fusion in (None, "blend") else fusion)
    return {
        "path": src.get("path") or src.get("model"),
        "version": src.get("version"),
        "sha256": src.get("sha256"),
        "arbitration": arb,
    }


def _resolve(route: str, agent: str):  # noqa: ANN202
    from sim.agents import make_agent
    from sim.road.routes import get_route

    return get_route(route), make_agent(agent)


def _supervisor(args: argparse.Namespace):  # noqa: ANN202
    from sim.hil.supervisors import make_supervisor

    if getattr(args, "supervisor", None) is None:
        if getattr(args, "attention", "watch") != "watch":
            raise _CliError("--attention needs --supervisor")
        return None
    return make_supervisor(
        args.supervisor,
        getattr(args, "budget", None),
        args.seed,
        attention=getattr(args, "attention", "watch"),
    )


def _gate(args: argparse.Namespace, policy: tuple | None):  # noqa: ANN202
    """The robot gate of --gate-p-to / --gate-uncertainty (None without), or a _CliError."""
    from sim.hil.gate import RobotGate

    p, u = args.gate_p_to, args.gate_uncertainty
    if p is None and u is None:
        return None
    if policy is None:
        raise _CliError(
            "--gate-p-to / --gate-uncertainty need a base agent with --model beside it (eq. 4: "
            "MOBC's P_to and uncertainty; --agent learned drives alone)"
        )
    try:
        gate = RobotGate(p, u)
    except ValueError as e:
        raise _CliError(str(e)) from None
    if u is not None:
        try:  # verified by _agent_spec already; the manifest says whether a posterior came
            man = json.loads(Path(policy[1]["path"]).with_suffix(".json").read_text())
        except (OSError, ValueError):
            man = {}
        if not man.get("posterior"):
            raise _CliError(
                "--gate-uncertainty needs a model with a posterior (hilobc train --mode bayes); "
                f"{policy[1]['path']} has none"
            )
    return gate


def _fusion(args: argparse.Namespace, policy: tuple | None):  # noqa: ANN202
    """The arbitration of --fusion and its options (None: the model's own, else eq. 4)."""
    from sim.hil.fusion import FusionConfig

    given = {k: getattr(args, k) for k in ("tau_on", "tau_off", "dwell_s") if getattr(args, k)
             is not None}  # fmt: skip
    flags = {k: True for k in ("brake_safe", "steer_only") if getattr(args, k)}
    if args.fusion is None and not given and not flags:
        return None
    if policy is None:
        raise _CliError("--fusion and its options arbitrate a base agent and MOBC: add --model")
    if given and args.fusion != "gate":
        raise _CliError("--tau-on / --tau-off / --dwell-s are options of --fusion gate")
    try:
        return FusionConfig(mode=args.fusion or "blend", **given, **flags)
    except (ValueError, TypeError) as e:
        raise _CliError(str(e)) from None


def cmd_drive(args: argparse.Namespace) -> int:
    from sim.agents import make_agent
    from sim.agents.base import make_policy
    from sim.hil.episode import run_route
    from sim.road.routes import get_route

    try:
        built = get_route(args.route)
        spec, kw, policy = _agent_spec(args)
        ag = make_agent(spec, **kw)
        sup = _supervisor(args)
        gate = _gate(args, policy)
        fusion = _fusion(args, policy)
    except _CliError as e:
        return _fail(str(e))
    except (KeyError, ValueError) as e:
        return _fail(str(e.args[0]))
    if policy or spec == "learned":
        import torch

        torch.set_num_threads(1)  # one episode: a single-sample forward pass per frame
    pol = make_policy(policy[0], **policy[1]) if policy else None
    if args.video:
        from sim.video import DriveRecorder

        try:
            with DriveRecorder(args.video) as vr:
                res = run_route(built, ag, seed=args.seed, supervisor=sup, policy=pol, gate=gate,
                                fusion=fusion, cameras=True, observer=vr.observe,
                                on_frame=vr.on_frame)  # fmt: skip
        except OSError as e:
            return _fail(f"cannot write the video {args.video}: {e}")
        print(f"wrote {vr.writer.frames} frames to {args.video}", file=sys.stderr)
    else:
        res = run_route(built, ag, seed=args.seed, supervisor=sup, policy=pol, gate=gate,
                        fusion=fusion)  # fmt: skip
    model = _model_json(kw, policy, res.fusion)
    if args.json:
        print(json.dumps(res.to_json() | {"model": model}))
        return 0
    with_model = f" + MOBC {model['version'] or model['path']} ({res.fusion})" if policy else ""
    print(
        f"{res.route} with {res.agent}{with_model}: DS {res.ds:.1f}  RC {res.rc:.1f}  IS {res.is_:.3f}  "
        f"({res.steps} steps, {res.duration_s:.1f} s simulated, {res.wall_s:.1f} s wall)"
    )
    if res.p_to_mean is not None:
        print(f"  P_to: mean {res.p_to_mean:.3f}, > 0.5 on {100 * res.p_to_high:.1f} % of frames")
        print(f"  fusion {res.fusion}: MOBC held control on {100 * res.mobc_share:.1f} % of frames")
    if res.uncertainty_mean is not None:
        print(f"  uncertainty: mean {res.uncertainty_mean:.4f}, max {res.uncertainty_max:.4f}")
    if gate is not None:
        print(f"  robot gate: {res.requests} takeover requests, {res.request_frames} frames")
    if res.failure:
        print(f"  ended early: {res.failure}")
    if sup is not None:
        print(
            f"  supervisor {sup.name}: {res.interventions} interventions, {len(res.intervention_frames)} frames"
        )
    for inf in res.infractions:
        print(
            f"  frame {inf['frame']:5d}  {inf['type']:<20s} at ({inf['x']:.0f}, {inf['y']:.0f})  {inf['detail']}"
        )
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from workflow.videos import VideoError, episode_video

    try:
        engine = _open_db(args.db, create=False)
    except _CliError as e:
        return _fail(str(e))
    try:
        n = episode_video(engine, args.episode, args.video)
    except VideoError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"cannot write the video {args.video}: {e}")
    finally:
        engine.dispose()
    print(f"wrote episode {args.episode}: {n} frames to {args.video}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from sim.hil.episode import run_route
    from sim.sensors.cameras import CAMERA_NAMES

    try:
        built, ag = _resolve(args.route, args.agent)
    except KeyError as e:
        return _fail(str(e.args[0]))
    if (args.out is None) == (args.video is None):
        return _fail("give --out DIR (PNGs) or --video MP4")
    if args.video:
        from sim.video import DriveRecorder

        try:
            with DriveRecorder(args.video) as vr:
                run_route(built, ag, seed=args.seed, cameras=True, observer=vr.observe,
                          on_frame=vr.on_frame, max_steps=args.frames * args.every)  # fmt: skip
        except OSError as e:
            return _fail(f"cannot write the video {args.video}: {e}")
        print(f"wrote {vr.writer.frames} frames to {args.video} ({built.spec.id})")
        return 0
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return _fail(f"cannot create output directory {out}: {e}")
    written = 0

    def save(world) -> None:  # noqa: ANN001
        nonlocal written
        if world.frame % args.every:
            return
        cams = world.render()
        for name, img in zip(CAMERA_NAMES, cams.views(), strict=True):
            if not cv2.imwrite(str(out / f"{world.frame:05d}_{name}.png"), img):
                raise OSError(f"could not write {out}")
        cv2.imwrite(str(out / f"{world.frame:05d}_bev.png"), world.render_birdseye())
        written += 1

    try:
        res = run_route(
            built, ag, seed=args.seed, observer=save, max_steps=args.frames * args.every
        )
    except OSError as e:
        return _fail(str(e))
    print(f"wrote {written} frames x 4 images to {out} ({res.route}, {built.spec.condition.name})")
    return 0


def _suite_agent_supervisor(args: argparse.Namespace) -> list[str]:
    """Validate --suite/--seed, --agent and --supervisor; the route ids, or a _CliError."""
    from sim.agents import registered_agents
    from sim.hil.evaluate import resolve_suite
    from sim.hil.supervisors import PROFILES

    try:
        ids = resolve_suite(args.suite, args.seed)
    except KeyError as e:
        raise _CliError(str(e.args[0])) from None
    known = registered_agents()
    if args.agent not in known:
        raise _CliError(f"unknown agent {args.agent!r}; known agents: {', '.join(known)}")
    if args.supervisor is not None and args.supervisor not in PROFILES:
        raise _CliError(f"unknown supervisor {args.supervisor!r}; known: {', '.join(PROFILES)}")
    return ids


def cmd_eval(args: argparse.Namespace) -> int:
    from sim.hil.evaluate import evaluate

    try:
        ids = _suite_agent_supervisor(args)
    except _CliError as e:
        return _fail(str(e))
    from tqdm import tqdm

    try:
        spec, kw, policy = _agent_spec(args)
        gate = _gate(args, policy)
        fusion = _fusion(args, policy)
        if args.attention != "watch" and args.supervisor is None:
            raise _CliError("--attention needs --supervisor")
    except _CliError as e:
        return _fail(str(e))
    workers = _workers(args.workers, len(ids), "routes")
    bar = tqdm(
        total=len(ids), desc=f"eval {args.agent}", unit="route", disable=args.json, file=sys.stderr
    )
    try:
        res = evaluate(
            ids,
            spec,
            agent_kwargs=kw,
            seed=args.seed,
            workers=workers,
            supervisor=args.supervisor,
            budget=args.budget,
            progress=lambda r: bar.update(1),
            policy=policy,
            gate=gate,
            attention=args.attention,
            fusion=fusion,
            backend=args.backend,
        )
    finally:
        bar.close()
    res["model"] = _model_json(kw, policy, (res["routes"] or [{}])[0].get("fusion"))
    if args.json:
        print(json.dumps(res))
        return 0
    from rich.table import Table

    title = (
        f"{args.agent}"
        + (f" + MOBC {res['model']['version'] or res['model']['path']}" if policy else "")
        + (f" + {args.supervisor} supervisor" if args.supervisor else "")
        + f" on {args.suite} (seed {args.seed})"
    )
    t = Table(title=title)
    unc = bool(res["groups"]) and all("uncertainty_mean" in v for v in res["groups"].values())
    cols = ["group", "routes", "DS", "RC", "IS"]
    cols += ["mean P_to", "P_to > 0.5", "MOBC drives"] if policy else []
    cols += ["uncertainty"] if unc else []
    cols += ["intervention frames"] if args.supervisor else []
    cols += ["robot requests"] if gate is not None else []
    for col in cols:
        t.add_column(col)
    for g, v in res["groups"].items():
        extra = (
            [f"{v['p_to_mean']:.3f}", f"{100 * v['p_to_high']:.1f} %",
             f"{100 * v.get('mobc_share', 0.0):.1f} %"]
            if policy else []
        )  # fmt: skip
        extra += [f"{v['uncertainty_mean']:.4f}"] if unc else []
        extra += [str(v["intervention_frames"])] if args.supervisor else []
        extra += [str(v["requests"])] if gate is not None else []
        t.add_row(g, str(v["n"]), f"{v['ds']:.1f}", f"{v['rc']:.1f}", f"{v['is']:.3f}", *extra)
    _console().print(t)
    return 0


def _open_db(url: str, create: bool = True):  # noqa: ANN202
    """``open_database`` with its errors as one line (``create=False`` for reading commands)."""
    from storage.engine import DatabaseError, redact_text
    from storage.migrate import SchemaError
    from storage.schema import open_database

    try:
        return open_database(url, create=create)
    except (SchemaError, DatabaseError) as e:
        raise _CliError(redact_text(str(e), url)) from None


class _CliError(Exception):
    pass


def _db_errors() -> tuple[type[BaseException], ...]:
    from storage.engine import DatabaseError
    from storage.migrate import SchemaError

    return (DatabaseError, SchemaError)


def _workers(requested: int, n_jobs: int, what: str) -> int:
    """``--workers`` capped at the work and the cores; says so when it caps."""
    from sim.jobs import effective_workers

    n = effective_workers(requested, n_jobs)
    if n < requested:
        print(
            f"note: --workers {requested} capped to {n} ({n_jobs} {what}, {os.cpu_count()} cores)",
            file=sys.stderr,
        )
    return n


def cmd_db(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from storage.engine import DatabaseError, explain_db_error, make_engine, redact
    from storage.migrate import current_revision, head_revision, upgrade

    where = redact(args.db)
    try:
        engine = make_engine(args.db, create=args.action == "upgrade")
        if args.action == "prune-views":
            return _prune_views(engine, args)
        if args.action == "upgrade":
            before = current_revision(engine)
            rev = upgrade(engine)
            done = "already" if before == rev else f"upgraded from {before or 'empty'};"
            print(f"{where}: {done} at revision {rev} (head {head_revision()})")
        else:
            print(f"{where}: revision {current_revision(engine)} (head {head_revision()})")
    except DatabaseError as e:
        return _fail(str(e))
    except SQLAlchemyError as e:
        return _fail(explain_db_error(e, args.db))
    return 0


def _prune_views(engine, args: argparse.Namespace) -> int:  # noqa: ANN001
    from storage.retention import KEEP_CONTEXT, prune_views

    if args.keep_hours is None or not args.keep_hours >= 0:
        return _fail("prune-views needs --keep-hours H (>= 0): views of frames older than that")
    r = prune_views(engine, args.keep_hours, dry_run=args.dry_run)
    if r.skipped:
        print(f"nothing pruned: {r.skipped}")
        return 0
    verb = "would clear" if args.dry_run else "cleared"
    print(f"{verb} the views of {r.frames} frames in {r.episodes} episodes "
          f"({r.bytes / 2**20:.1f} MiB); interventions, relabelled spans and {KEEP_CONTEXT} "
          "frames around them, D_Init and the last "
          f"{args.keep_hours:g} h keep theirs")  # fmt: skip
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from storage.engine import redact

    try:
        ids = _suite_agent_supervisor(args)
        spec, kw, policy = _agent_spec(args)
    except _CliError as e:
        return _fail(str(e))
    if not 1 <= args.quality <= 100:
        return _fail("--quality must be in 1..100")
    if not 0.0 <= args.noise <= 1.0:
        return _fail("--noise must be in [0, 1] (peak steer perturbation)")
    if args.budget is not None and not args.supervisor:
        return _fail("--budget caps a supervisor's interventions: give --supervisor too")
    try:
        _open_db(args.db).dispose()
    except _CliError as e:
        return _fail(str(e))
    from workflow.recording import collect_routes

    results = collect_routes(
        args.db,
        ids,
        spec,
        kw,
        policy,
        args.supervisor,
        args.seed,
        _workers(args.workers, len(ids), "routes"),
        args.quality,
        not args.no_images,
        args.noise,
        desc=f"collect {args.agent}",
        budget=args.budget,
        backend=args.backend,
    )
    frames = sum(r["frames_written"] for r in results)
    iv = sum(r["interventions"]["frames"] for r in results)
    cap = "" if args.budget is None else f" of a budget of {args.budget}"
    print(
        f"collected {len(results)} episodes, {frames} frames ({iv} intervention frames{cap}) "
        f"into {redact(args.db)}"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from storage.export import ExportError, export_parquet

    if not args.out.strip():
        return _fail("--out must name a directory")
    try:
        engine = _open_db(args.db, create=False)
    except _CliError as e:
        return _fail(str(e))
    try:
        counts = export_parquet(engine, args.out)
    except ExportError as e:
        return _fail(str(e), EXIT_RUNTIME)
    except OSError as e:
        return _fail(f"cannot write to {args.out}: {e}", EXIT_RUNTIME)
    print(
        f"exported {counts['episodes']} episodes, {counts['frames']} frames to {args.out}/frames.parquet"
    )
    return 0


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
        return _fail(str(e))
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
            opts = {k: getattr(args, k) for k in ("lr", "gamma_to", "iv_weight")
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
        engine = _open_db(args.db, create=role == "pi0")
    except (_CliError, ValueError) as e:
        return _fail(str(e))
    if role == "pi0" and context().main:
        ensure_d_init(engine, args.db, _workers(2, 6, "routes"))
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
        return _fail(str(e))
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
    return 0


ARCH_OPTIONS = ("backbone", "motion_inputs", "view_pool", "window", "route_targets",
                "no_state_encoder", "no_transformer")  # fmt: skip


def _model_config(args: argparse.Namespace):  # noqa: ANN202
    """The MOBC architecture the options ask for, or None when none was given (the default,
    or the warm-start parent's)."""
    from trainer.model import MobcConfig

    given = {k: getattr(args, k) for k in ARCH_OPTIONS if getattr(args, k, None) is not None}
    return MobcConfig(**given) if given else None


def _train_options(args: argparse.Namespace) -> dict:
    """``TrainConfig`` fields given on the command line (``hilobc rounds``)."""
    out = {k: getattr(args, k) for k in ("lr", "epochs", "gamma_to", "iv_weight")
           if getattr(args, k) is not None}  # fmt: skip
    if args.freeze_trunk:
        out["freeze_trunk"] = True
    return out


def _rounds_fusion(args: argparse.Namespace) -> dict | None:
    f = _fusion(args, ("mobc", {}))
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
            workers=_workers(args.workers, 64, "routes"), init_model=args.init_model,
            model=_model_config(args), out_dir=args.out, mode=args.mode,
            se_factor=args.se_factor, is_tolerance=args.is_tolerance,
            train_options=_train_options(args), fusion=_rounds_fusion(args),
        )  # fmt: skip
        if args.init_model:
            _agent_spec(argparse.Namespace(agent="learned", model=args.init_model, db=None))
        _open_db(args.db).dispose()
    except (ValueError, _CliError) as e:
        return _fail(str(e))
    try:
        rows = run_rounds(cfg)
    except (TrainingError, ValueError, KeyError) as e:
        return _fail(str(e.args[0]) if isinstance(e, KeyError) else str(e), 1)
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
        engine = _open_db(args.db, create=False)
    except _CliError as e:
        return _fail(str(e))
    try:
        if args.action == "activate":
            if args.id is None:
                return _fail("models activate needs a version id: hilobc models activate ID")
            rec = registry.promote(engine, args.id, reason="activate", force=args.force)
            print(f"model version {rec.id} is active ({rec.checkpoint_path})")
            return 0
        if args.action == "rollback":
            rec = registry.rollback(engine)
            print(f"rolled back: model version {rec.id} is active again ({rec.checkpoint_path})")
            return 0
    except registry.RegistryError as e:
        return _fail(str(e))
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
    _console().print(t)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from sim.hil.episode import run_route
    from sim.road.routes import get_route

    print(
        "HiL-OBC Lab demo: the expert drives a short route headless (the live server comes later)."
    )
    built = get_route(args.route)
    s = built.summary()
    print(f"route {s['id']}: {', '.join(s['scenarios'])}, {s['length_m']:.0f} m, {s['condition']}")
    for ins in built.instructions:
        print(f"  at {ins.s:6.1f} m: {ins.text}")
    res = run_route(built, "expert", seed=0)
    print(
        f"score: DS {res.ds:.1f}  RC {res.rc:.1f}  IS {res.is_:.3f}  "
        f"({res.steps} steps = {res.duration_s:.1f} s simulated in {res.wall_s:.1f} s)"
    )
    return 0


def _port_free(host: str, port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sk:
        try:
            sk.bind((host, port))
        except OSError:
            return False
    return True


def cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from server.settings import Settings
    from storage.engine import DatabaseError, redact
    from storage.schema import open_database

    over = {k: v for k, v in {
        "host": args.host, "port": args.port, "viser_port": args.viser_port, "db_url": args.db,
        "agent": args.agent, "routes": args.route, "model": args.model,
        "trainer_mode": args.trainer, "ui": False if args.no_ui else None,
    }.items() if v is not None}  # fmt: skip
    try:
        settings = Settings(**over)
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc'])) or 'settings'}: {x['msg']}"
                         for x in e.errors())  # fmt: skip
        raise _CliError(f"bad settings: {errs}") from None
    from server.loop import LoopConfig

    try:
        LoopConfig(routes=tuple(settings.routes), agent=settings.agent)
    except ValueError as e:
        raise _CliError(str(e)) from None
    # viser binds loopback only, whatever --host says (the API proxies it: server.dashboard).
    for what, host, port in (("API", settings.host, settings.port),
                             ("dashboard", "127.0.0.1", settings.viser_port)):  # fmt: skip
        if settings.ui or what == "API":
            if port and not _port_free(host, port):
                raise _CliError(f"the {what} port {port} on {host} is taken; choose "
                                f"another ({'--port' if what == 'API' else '--viser-port'})")  # fmt: skip
    from storage.lifecycle import check_integrity
    from storage.migrate import SchemaError

    try:
        # Reachable, at head and undamaged, before anything starts; the recovery pass is the
        # server's own (it reports it in /health).
        eng = open_database(settings.db_url, recover_stale=False)
        try:
            check_integrity(eng)
        finally:
            eng.dispose()
    except (DatabaseError, SchemaError) as e:
        raise _CliError(str(e)) from None
    import uvicorn

    from server.app import create_app

    h = settings.host
    print(f"HiL-OBC Lab live server: {settings.agent} on {', '.join(settings.routes)} at "
          f"{settings.rate_hz:g} Hz; database {redact(settings.db_url)}")  # fmt: skip
    if settings.ui:
        login = "  (log in with the API token)" if settings.api_token else ""
        print(f"  dashboard  http://{h}:{settings.port}/dashboard/{login}")
    print(f"  cockpit    http://{h}:{settings.port}/cockpit   (the supervision view on one screen)")
    print(f"  API        http://{h}:{settings.port}/docs   (session: /api/session)")
    print("  Ctrl-C stops it; the episode in progress is kept as aborted.", flush=True)
    from server.protocol import guarded_h11

    # ws_per_message_deflate off: the dashboard's frames are JPEG and zstd already.
    uvicorn.run(create_app(settings), host=h, port=settings.port, log_level="warning",
                workers=1, http=guarded_h11(settings.read_timeout_s),
                ws_per_message_deflate=False)  # fmt: skip
    return 0


def cmd_trainer(args: argparse.Namespace) -> int:
    from storage.engine import redact
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    if args.distributed:
        from trainer import distributed

        try:
            ddp = distributed.init_from_env("trainer")
        except RuntimeError as e:
            return _fail(str(e))
        try:
            if ddp.main:
                print(f"trainer: claiming queued rounds from {redact(args.db)} with {ddp.world} "
                      "ranks (Ctrl-C stops)", file=sys.stderr)  # fmt: skip
            worker_main(args.db, JOBS, threads=args.threads, once=args.once)
        finally:
            distributed.shutdown()
        return 0
    print(f"trainer: claiming queued rounds from {redact(args.db)} (Ctrl-C stops)",
          file=sys.stderr)  # fmt: skip
    worker_main(args.db, JOBS, threads=args.threads, once=args.once)
    return 0


class _Help(argparse.RawDescriptionHelpFormatter):
    """Shows meaningful defaults (not None/False) and keeps the examples' line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or "default" in h or action.required:
            return h
        return f"{h} (default: {d})"


SMOKE_HELP = "smoke = the fixed 6-route subset (long-00/01, short-00/01, tiny-00/01)"
SUITE_HELP = (
    f"smoke | full | long | short | tiny | comma-separated route ids ({SMOKE_HELP}; "
    "full = all 64 routes)"
)
MODEL_HELP = (
    "MOBC beside the agent through eq. 4 (a = P_to MOBC + (1 - P_to) agent; MOBC alone with "
    "--agent learned): a .safetensors path, 'active' or a version id (with --db)"
)
BUDGET_HELP = (
    "cap on the simulated supervisor's intervention frames per episode (15 Hz frames; "
    "0 = never intervene; default unlimited)"
)


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    from sim.agents import registered_agents
    from sim.hil.supervisors import PROFILES

    try:
        ver = version("hilobc-lab")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    agents = registered_agents()
    sups = list(PROFILES)
    p = argparse.ArgumentParser(
        prog="hilobc",
        description="HiL-OBC Lab: human-in-the-loop online behaviour cloning",
        epilog="Ctrl-C or SIGTERM stops any command cleanly (exit 130 / 143): episodes in "
        "progress are marked aborted and every committed frame is kept.",
    )
    p.add_argument("--version", action="version", version=f"hilobc {ver}")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    def cmd(name: str, helptext: str, example: str) -> argparse.ArgumentParser:
        return sub.add_parser(
            name,
            help=helptext,
            description=helptext,
            epilog=f"example:\n  {example}",
            formatter_class=_Help,
        )

    def agent_arg(q: argparse.ArgumentParser, required: bool) -> None:
        kw: dict = {"required": True} if required else {"default": "expert"}
        q.add_argument("--agent", metavar="AGENT", help=f"one of: {', '.join(agents)}", **kw)

    def sup_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--supervisor", default=None, metavar="SUPERVISOR",
            help=f"simulated supervisor: {' | '.join(sups)} (default: none)",
        )  # fmt: skip

    def gate_args(q: argparse.ArgumentParser) -> None:
        from sim.hil.supervisors import ATTENTION

        g = q.add_argument_group("robot-gated intervention (sim.hil.gate; needs --model)")
        g.add_argument("--gate-p-to", type=float, default=None, metavar="P",
                       help="MOBC requests a takeover when its P_to exceeds P (0..1)")  # fmt: skip
        g.add_argument("--gate-uncertainty", type=float, default=None, metavar="U",
                       help="... or when its epistemic uncertainty exceeds U (a bayes model)")  # fmt: skip
        g.add_argument("--attention", choices=ATTENTION, default="watch",
                       help="the simulated supervisor watches every frame (default) or acts "
                       "only on requests: T over its threshold or the robot gate")  # fmt: skip
        from sim.hil.fusion import FUSIONS

        f = q.add_argument_group("arbitration of base and MOBC (sim.hil.fusion; needs --model)")
        f.add_argument("--fusion", choices=FUSIONS, default=None,
                       help="blend: the paper's eq. 4; gate: MOBC drives while P_to is high "
                       "(default: the model's manifest, else blend)")  # fmt: skip
        f.add_argument("--tau-on", type=float, default=None, help="gate: take over above (0.5)")
        f.add_argument("--tau-off", type=float, default=None, help="gate: hand back below (0.3)")
        f.add_argument("--dwell-s", type=float, default=None, help="gate: hold at least [s] (1)")
        f.add_argument("--brake-safe", action="store_true",
                       help="the larger brake wins, no throttle while either brakes")  # fmt: skip
        f.add_argument("--steer-only", action="store_true",
                       help="MOBC's authority on the steering only")  # fmt: skip

    def model_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("--model", default=None, help=MODEL_HELP)
        q.add_argument(
            "--db",
            default=None,
            help="the model registry for --model active|ID (and --agent learned)",
        )

    def arch_args(q: argparse.ArgumentParser) -> None:
        from trainer.model import BACKBONE_HELP, MOTION_INPUTS, VIEW_POOLS

        g = q.add_argument_group("MOBC architecture (a new model; a warm start keeps its parent's)")
        g.add_argument("--backbone", default=None, help=BACKBONE_HELP)
        g.add_argument("--motion-inputs", choices=list(MOTION_INPUTS), default=None,
                       help="motion fields read (default pose)")  # fmt: skip
        g.add_argument("--view-pool", choices=list(VIEW_POOLS), default=None,
                       help="per-view token: a 3x4 grid of cells (default) or one average")  # fmt: skip
        g.add_argument(
            "--window", type=_positive_int, default=None, help="frames of history (default 4)"
        )
        g.add_argument("--no-route-targets", dest="route_targets", action="store_const",
                       const=False, default=None, help="do not read the route target points")  # fmt: skip
        g.add_argument("--no-state-encoder", action="store_const", const=True, default=None,
                       help="ablation: linear projections instead of the CNNs")  # fmt: skip
        g.add_argument("--no-transformer", action="store_const", const=True, default=None,
                       help="ablation: an MLP instead of the Transformer")  # fmt: skip

    def workers_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--workers", type=_positive_int, default=2,
            help="worker processes (capped at the routes and the cores)",
        )  # fmt: skip

    def backend_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--backend", choices=["local", "ray"], default="local",
            help="local: worker processes here; ray: one Ray task per route, on the cluster at "
            "$RAY_ADDRESS or a local Ray with --workers CPUs (pip install '.[ray]')",
        )  # fmt: skip

    # The same database as `hilobc serve` (its Settings read HILOBC_DB_URL): a container or a
    # station sets it once for every command.
    default_db = os.environ.get("HILOBC_DB_URL") or "sqlite:///data/hilobc.db"

    def db_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--db", default=default_db,
            help="a SQLite path (data/x.db) or URL (sqlite:///data/x.db, postgresql://user@host/db;"
                 " default: $HILOBC_DB_URL, else sqlite:///data/hilobc.db)",
        )  # fmt: skip

    ag = cmd("agents", "list the agents: built-in and plugins (entry points of hilobc.agents)",
             "hilobc agents --json")  # fmt: skip
    ag.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ag.set_defaults(func=cmd_agents)

    r = cmd("routes", "list the route suite", "hilobc routes --seed 7 --json | head -c 300")
    r.add_argument("--seed", type=_seed, default=0, help="suite seed (0 = the fixed suite)")
    r.add_argument("--json", action="store_true", help="print JSON instead of a table")
    r.set_defaults(func=cmd_routes)

    d = cmd(
        "drive", "drive one route headless and print its score",
        "hilobc drive --route tiny-02 --agent weak --supervisor experienced --json",
    )  # fmt: skip
    d.add_argument(
        "--route", required=True, type=_nonempty("--route"),
        help="route id, e.g. tiny-03 or s777/long-03",
    )  # fmt: skip
    agent_arg(d, required=False)
    d.add_argument("--seed", type=_seed, default=0, help="episode seed (traffic)")
    model_args(d)
    sup_arg(d)
    d.add_argument("--budget", type=_nonneg_int, default=None, help=BUDGET_HELP)
    gate_args(d)
    d.add_argument("--json", action="store_true", help="print the result as JSON")
    d.add_argument("--video", default=None, type=_nonempty("--video"), metavar="MP4",
                   help="also write the drive as an H.264 video: the three views, the "
                   "bird's-eye view and a HUD (who drives, instruction, speed, T, P_to, "
                   "infractions)")  # fmt: skip
    d.set_defaults(func=cmd_drive)

    rp = cmd("replay", "render a recorded episode from its stored frames as a video",
             "hilobc replay --db data/hilobc.db --episode 3 --video results/ep3.mp4")  # fmt: skip
    db_arg(rp)
    rp.add_argument("--episode", required=True, type=_positive_int, help="episode id")
    rp.add_argument("--video", required=True, type=_nonempty("--video"), metavar="MP4",
                    help="the MP4 to write")  # fmt: skip
    rp.set_defaults(func=cmd_replay)

    ev = cmd(
        "eval", "evaluate an agent on a suite (parallel processes)",
        "hilobc eval --suite smoke --agent greedy --workers 2",
    )  # fmt: skip
    ev.add_argument("--suite", default="smoke", type=_nonempty("--suite"), help=SUITE_HELP)
    ev.add_argument("--seed", type=_seed, default=0, help="draw the suite from this seed")
    agent_arg(ev, required=True)
    sup_arg(ev)
    model_args(ev)
    ev.add_argument("--budget", type=_nonneg_int, default=None, help=BUDGET_HELP)
    gate_args(ev)
    workers_arg(ev)
    backend_arg(ev)
    ev.add_argument("--json", action="store_true", help="print the result as JSON")
    ev.set_defaults(func=cmd_eval)

    rn = cmd(
        "render", "write PNGs of the three views and a bird's-eye view",
        "hilobc render --route tiny-00 --frames 3 --out results/render",
    )  # fmt: skip
    rn.add_argument("--route", required=True, type=_nonempty("--route"))
    rn.add_argument("--frames", type=_positive_int, default=10, help="frames to save")
    rn.add_argument("--every", type=_positive_int, default=1, help="save every N-th step")
    rn.add_argument("--out", default=None, type=_nonempty("--out"),
                    help="output directory for the PNGs")  # fmt: skip
    rn.add_argument("--video", default=None, type=_nonempty("--video"), metavar="MP4",
                    help="write the frames as an H.264 video with the HUD instead")  # fmt: skip
    agent_arg(rn, required=False)
    rn.add_argument("--seed", type=_seed, default=0)
    rn.set_defaults(func=cmd_render)

    db = cmd(
        "db", "database schema: upgrade (Alembic) or show the revision; prune-views: clear "
        "the camera views no training set needs (storage.retention)",
        "hilobc db upgrade --db data/hilobc.db\n"
        "  hilobc db prune-views --keep-hours 24 --dry-run --db data/hilobc.db",
    )  # fmt: skip
    db.add_argument("action", choices=["upgrade", "revision", "prune-views"])
    db.add_argument(
        "--keep-hours",
        type=float,
        default=None,
        help="prune-views: keep every view of episodes that ended this recently",
    )
    db.add_argument("--dry-run", action="store_true", help="prune-views: only report")
    db_arg(db)
    db.set_defaults(func=cmd_db)

    co = cmd(
        "collect", "run headless episodes into the database",
        "hilobc collect --suite smoke --agent weak --supervisor experienced --db data/x.db",
    )  # fmt: skip
    co.add_argument("--suite", default="smoke", type=_nonempty("--suite"), help=SUITE_HELP)
    co.add_argument("--seed", type=_seed, default=0, help="suite and episode seed")
    agent_arg(co, required=True)
    sup_arg(co)
    co.add_argument(
        "--model", default=None, help=MODEL_HELP + "; frames record its version and P_to"
    )
    db_arg(co)
    workers_arg(co)
    backend_arg(co)
    co.add_argument(
        "--quality", type=int, default=85, help="JPEG quality of the camera views (1..100)"
    )
    co.add_argument("--no-images", action="store_true", help="do not render or store camera views")
    co.add_argument(
        "--budget", type=_nonneg_int, default=None,
        help="cap on the supervisor's intervention frames for the WHOLE collection (shared by "
        "all workers; recorded on every episode); default unlimited",
    )  # fmt: skip
    co.add_argument(
        "--noise",
        type=float,
        default=0.0,
        help="peak steer perturbation for expert data (DART, sim/hil/noise.py), e.g. 0.15; 0 = none",
    )
    co.set_defaults(func=cmd_collect)

    ex_ = cmd(
        "export", "export the database to Parquet (atomic: a failed export changes nothing)",
        "hilobc export --db data/hilobc.db --out results/export",
    )  # fmt: skip
    db_arg(ex_)
    ex_.add_argument(
        "--out", required=True, help="output directory (frames.parquet, episodes.parquet)"
    )
    ex_.add_argument("--format", default="parquet", choices=["parquet"], help="output format")
    ex_.set_defaults(func=cmd_export)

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
                choices=["active", "none", "auto"],
                default="auto",
                help="warm-start from the active model (auto: when there is one)",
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
            tr.add_argument("--lr", type=float, default=None, help="learning rate")
            tr.add_argument("--gamma-to", type=float, default=None, help="focal gamma of L_to")
            tr.add_argument("--iv-weight", type=float, default=None,
                            help="weight of intervention frames in the action loss")  # fmt: skip
        tr.add_argument(
            "--epochs", type=_positive_int, default=None, help="override the scale's epochs"
        )
        tr.add_argument(
            "--max-samples", type=_positive_int, default=None, help="cap training samples per epoch"
        )
        tr.add_argument(
            "--max-frames",
            type=_positive_int,
            default=None,
            help="train on the oldest episodes holding at most this many frames",
        )
        tr.add_argument(
            "--workers", type=_nonneg_int, default=0, help="DataLoader worker processes"
        )
        tr.add_argument(
            "--threads", type=_positive_int, default=max(1, min(os.cpu_count() or 1, 8)),
            help="torch threads for training (per rank with --distributed)",
        )  # fmt: skip
        tr.add_argument(
            "--micro-batches", type=_positive_int, default=1, metavar="M",
            help="accumulate gradients over M micro-batches per step (less memory; with M = N "
            "one process takes the steps of N --distributed ranks)",
        )  # fmt: skip
        tr.add_argument(
            "--distributed", action="store_true",
            help="train with DDP under torchrun (torchrun --nproc-per-node N -m server.cli "
            f"{name} --distributed ...): gloo on the CPU, NCCL on GPUs; rank 0 writes and "
            "registers the checkpoint",
        )  # fmt: skip
        tr.set_defaults(func=cmd_train)

    ro = cmd(
        "rounds", "online rounds (Algorithm 1): deploy with a supervisor, train, validate, promote",
        "hilobc rounds --agent weak --supervisor experienced --rounds 2 --scale smoke --db data/loop.db",
    )  # fmt: skip
    agent_arg(ro, required=True)
    ro.add_argument("--supervisor", required=True, type=_nonempty("--supervisor"),
                    help="simulated supervisor profile (experienced, inexperienced)")  # fmt: skip
    ro.add_argument("--rounds", type=_positive_int, required=True, help="rounds to have finished")
    db_arg(ro)
    ro.add_argument("--scale", choices=["smoke", "full", "ci"], default="smoke",
                    help="smoke: 6 deployment and 4 validation routes, minutes per round; "
                    "full: 64 and 12; ci: 2 and 2 tiny routes (tests)")  # fmt: skip
    ro.add_argument("--budget", type=_nonneg_int, default=None,
                    help="cap on intervention frames per deployment (whole collection)")  # fmt: skip
    ro.add_argument("--capacity", type=_positive_int, default=None,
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
        "--threads", type=_positive_int, default=max(1, min(os.cpu_count() or 1, 8)),
        help="torch threads for training",
    )  # fmt: skip
    ro.add_argument("--json", action="store_true", help="print the rounds as JSON")
    g = ro.add_argument_group("learning (issue 'learn'; defaults: the paper's)")
    g.add_argument("--freeze-trunk", action="store_true",
                   help="finetune the last layer and heads on cached trunk tokens")  # fmt: skip
    g.add_argument("--lr", type=float, default=None, help="learning rate of a round")
    g.add_argument("--epochs", type=_positive_int, default=None, help="epochs of a round")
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
    g.add_argument("--brake-safe", action="store_true", help="the larger brake wins")
    g.add_argument("--steer-only", action="store_true", help="MOBC steers, the base pedals")
    arch_args(ro)
    ro.set_defaults(func=cmd_rounds)

    mo = cmd(
        "models", "list model versions; activate one; roll back to the previous one",
        "hilobc models --db data/hilobc.db   |   hilobc models activate 3   |   hilobc models rollback",
    )  # fmt: skip
    mo.add_argument("action", nargs="?", choices=["list", "activate", "rollback"], default="list")
    mo.add_argument("id", nargs="?", type=_positive_int, default=None, help="version id (activate)")
    mo.add_argument("--force", action="store_true",
                    help="activate a rejected version anyway (validation refused it)")  # fmt: skip
    db_arg(mo)
    mo.add_argument("--json", action="store_true", help="print JSON instead of a table")
    mo.set_defaults(func=cmd_models)

    sv = cmd(
        "serve", "the live supervision server: REST API, control WebSocket, dashboard, trainer",
        "hilobc serve --db data/hilobc.db --agent weak --route tiny-00 --route short-00",
    )  # fmt: skip
    sv.add_argument("--host", default=None, help="bind address (default 127.0.0.1: loopback)")
    sv.add_argument("--port", type=int, default=None, help="API port (default 8000)")
    sv.add_argument(
        "--viser-port",
        type=int,
        default=None,
        help="viser's internal loopback port, never published (default: a free one; "
        "the dashboard is served by the API at /dashboard/)",
    )
    sv.add_argument("--db", default=None, help="database URL (default sqlite:///data/hilobc.db)")
    sv.add_argument("--agent", default=None, help="base agent (default weak)")
    sv.add_argument("--route", action="append", default=None,
                    help="a route of the playlist (repeat; default tiny-00 short-00 long-00)")  # fmt: skip
    sv.add_argument("--model", default=None,
                    help="MOBC beside the agent: active (default), ID, PATH, pi0 or none")  # fmt: skip
    sv.add_argument("--trainer", choices=["inprocess", "external", "off"], default=None,
                    help="who trains queued rounds (default inprocess)")  # fmt: skip
    sv.add_argument("--no-ui", action="store_true", help="no dashboard (API only)")
    sv.set_defaults(func=cmd_serve)

    tw = cmd("trainer", "claim and run the live server's queued training rounds (external mode)",
             "hilobc trainer --db postgresql://hilobc@db/hilobc")  # fmt: skip
    tw.add_argument("--db", default=default_db,
                    help="database URL (default: $HILOBC_DB_URL, else sqlite:///data/hilobc.db)")  # fmt: skip
    tw.add_argument("--threads", type=_positive_int, default=1, help="torch threads")
    tw.add_argument("--once", action="store_true", help="run at most one round, then exit")
    tw.add_argument("--distributed", action="store_true",
                    help="train each round with DDP under torchrun (torchrun --nproc-per-node N "
                    "-m server.cli trainer --distributed): rank 0 claims, validates, promotes")  # fmt: skip
    tw.set_defaults(func=cmd_trainer)

    dm = cmd(
        "demo", "headless demo drive (the expert on one route)", "hilobc demo --route short-01"
    )
    dm.add_argument("--route", default="short-01", type=_nonempty("--route"))
    dm.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> None:
    from sim.jobs import JobError, JobStopped, install_stop_handlers

    install_stop_handlers()
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            code = args.func(args)
        except KeyError as e:
            code = _fail(str(e.args[0]))
        except JobError as e:
            code = _fail(str(e), EXIT_RUNTIME)
        except _CliError as e:
            code = _fail(str(e))
        sys.stdout.flush()
    except JobStopped as e:
        print(
            f"hilobc: {e} (exit {e.exit_code}); any episode being recorded was marked aborted, "
            "its committed frames are kept",
            file=sys.stderr,
        )
        code = e.exit_code
    except BrokenPipeError:
        # The reader (| head) went away: no traceback; stdout is pointed at /dev/null so the
        # interpreter's final flush does not fail again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = 141
    raise SystemExit(code)


if __name__ == "__main__":
    main()
