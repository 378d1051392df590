"""``hilobc serve | trainer | demo``: the live supervision server, the external trainer worker
and the headless demo."""

from __future__ import annotations

import argparse
import os
import sys

from hilobc.common import CliError, Command, default_db, fail, nonempty, positive_int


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
        # As uvicorn and viser bind: connections of a server that just stopped (TIME_WAIT)
        # must not make the port look taken; a listening socket still does.
        sk.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sk.bind((host, port))
        except OSError:
            return False
    return True


def _quiet_bars_in_logs() -> None:
    """Into a log file rather than a terminal, no progress bars from the trainer (tqdm's carriage
    returns made a log one long line): rounds and evaluations report progress on the API."""
    if not sys.stderr.isatty():
        os.environ.setdefault("TQDM_DISABLE", "1")  # the trainer child inherits it


def cmd_serve(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    _quiet_bars_in_logs()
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
        raise CliError(f"bad settings: {errs}") from None
    from server.loop import LoopConfig

    try:
        LoopConfig(routes=tuple(settings.routes), agent=settings.agent)
    except ValueError as e:
        raise CliError(str(e)) from None
    # viser binds loopback only, whatever --host says (the API proxies it: server.dashboard).
    for what, host, port in (("API", settings.host, settings.port),
                             ("dashboard", "127.0.0.1", settings.viser_port)):  # fmt: skip
        if settings.ui or what == "API":
            if port and not _port_free(host, port):
                raise CliError(f"the {what} port {port} on {host} is taken; choose "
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
        raise CliError(str(e)) from None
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
    _quiet_bars_in_logs()
    from storage.engine import redact
    from trainer.worker import worker_main
    from workflow.jobs import JOBS

    if args.distributed:
        from trainer import distributed

        try:
            ddp = distributed.init_from_env("trainer")
        except RuntimeError as e:
            return fail(str(e))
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


def add_commands(cmd: Command) -> None:
    """Register this group's commands (``cmd`` makes a subcommand parser)."""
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
    tw.add_argument("--db", default=default_db(),
                    help="database URL (default: $HILOBC_DB_URL, else sqlite:///data/hilobc.db)")  # fmt: skip
    tw.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    tw.add_argument("--once", action="store_true", help="run at most one round, then exit")
    tw.add_argument("--distributed", action="store_true",
                    help="train each round with DDP under torchrun (torchrun --nproc-per-node N "
                    "-m hilobc trainer --distributed): rank 0 claims, validates, promotes")  # fmt: skip
    tw.set_defaults(func=cmd_trainer)

    dm = cmd(
        "demo", "headless demo drive (the expert on one route)", "hilobc demo --route short-01"
    )
    dm.add_argument("--route", default="short-01", type=nonempty("--route"))
    dm.set_defaults(func=cmd_demo)
