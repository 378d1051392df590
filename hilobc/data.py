"""``hilobc db | collect | export``: the database, expert collection (D_Init) and the dataset
export."""

from __future__ import annotations

import argparse

from hilobc.common import (
    EXIT_RUNTIME,
    MODEL_HELP,
    CliError,
    Command,
    agent_spec,
    backend_arg,
    check_suite,
    db_arg,
    fail,
    nonneg_int,
    open_db,
    suite_args,
    worker_count,
    workers_arg,
)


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
        return fail(str(e))
    except SQLAlchemyError as e:
        return fail(explain_db_error(e, args.db))
    return 0


def _prune_views(engine, args: argparse.Namespace) -> int:
    from storage.retention import KEEP_CONTEXT, prune_views

    if args.keep_hours is None or not args.keep_hours >= 0:
        return fail("prune-views needs --keep-hours H (>= 0): views of frames older than that")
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
        ids = check_suite(args)
        spec, kw, policy = agent_spec(args)
    except CliError as e:
        return fail(str(e))
    if not 1 <= args.quality <= 100:
        return fail("--quality must be in 1..100")
    if not 0.0 <= args.noise <= 1.0:
        return fail("--noise must be in [0, 1] (peak steer perturbation)")
    if args.budget is not None and not args.supervisor:
        return fail("--budget caps a supervisor's interventions: give --supervisor too")
    try:
        open_db(args.db).dispose()
    except CliError as e:
        return fail(str(e))
    from workflow.recording import collect_routes

    results = collect_routes(
        args.db,
        ids,
        spec,
        kw,
        policy,
        args.supervisor,
        args.seed,
        worker_count(args.workers, len(ids), "routes"),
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
        return fail("--out must name a directory")
    try:
        engine = open_db(args.db, create=False)
    except CliError as e:
        return fail(str(e))
    try:
        counts = export_parquet(engine, args.out)
    except ExportError as e:
        return fail(str(e), EXIT_RUNTIME)
    except OSError as e:
        return fail(f"cannot write to {args.out}: {e}", EXIT_RUNTIME)
    print(
        f"exported {counts['episodes']} episodes, {counts['frames']} frames to {args.out}/frames.parquet"
    )
    return 0


def add_commands(cmd: Command) -> None:
    """Register this group's commands (``cmd`` makes a subcommand parser)."""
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
    suite_args(co, "suite and episode seed")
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
        "--budget", type=nonneg_int, default=None,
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
